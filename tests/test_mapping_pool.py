"""The process's pool of map storage (scfusion_ti/mapping/pool.py): a released map's tree comes back
to the next map of its layout exactly as a new tree, maps alive at once never share one, a reused
map fed by an integrator of another sensor model gets that model's voxels, a dropped map gives its
tree back, and
making, filling and releasing a map 30 times keeps resident memory flat.

One tree layout of this module's own, two trees: every tree held costs the process for good (a test
process that holds about 14 trees with blocks in them crashes in Taichi), so the new-tree references
are taken once, from the module's first two maps. A map of a nearby layout shares those trees."""

# No `from __future__ import annotations`: Taichi reads the kernel's annotation as a type.

import gc
from dataclasses import dataclass, replace

import numpy as np
import pytest
import taichi as ti

from scfusion_ti.config import Config, load_config
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.kernels import mapping
from scfusion_ti.mapping import BlockData, DepthIntegrator, IntegrationStats, OccupancyMap
from scfusion_ti.mapping.memory import resident_bytes
from scfusion_ti.mapping.occupancy_map import voxel_layout
from scfusion_ti.mapping.pool import POOL
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory

WIDTH, HEIGHT = 160, 120
K = intrinsics_matrix(577.87 / 4, 577.87 / 4, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
WORLD_TO_MAP = world_to_map_for_up("z")
ORIGIN = np.array([-3.2, -0.4, -3.2])  # the analytic room inside, map y from 0.4 m below the floor
ELSEWHERE = ORIGIN + np.array([0.4, 0.0, 0.4])
# 17 x 8 x 16 blocks, on a tree of 32 x 16 x 16 (pool.tree_layout): a tree no other test module uses.
LAYOUT = ["map.extent=[6.8, 3.2, 6.4]", "map.below_camera=1.6"]
# 18 x 8 x 16 blocks: another layout, the same tree.
NEARBY_LAYOUT = ["map.extent=[7.2, 3.2, 6.4]", "map.below_camera=1.6"]
DENSE_FIELDS = ("touched_stamp", "touched_list", "counters")


@dataclass
class NewTree:
    """What maps on trees nobody used before hold: when made, after integrating the frames, and every
    block's voxels right after activating them all."""

    empty: dict
    stats: list[IntegrationStats]
    voxels: BlockData
    integrated: dict
    activated: BlockData


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config(overrides=LAYOUT)


@pytest.fixture(scope="module")
def integrator(config) -> DepthIntegrator:
    return DepthIntegrator(config.input, config.sensor_model)


@pytest.fixture(scope="module")
def frames() -> list[tuple[np.ndarray, np.ndarray]]:
    room = box_room()
    return [(room.render_depth(pose, K, WIDTH, HEIGHT), pose) for pose in orbit_trajectory(4)]


@pytest.fixture(scope="module")
def new_tree(taichi_cpu, config, integrator, frames) -> NewTree:
    assert POOL.tree_count(voxel_layout(config.map)) == 0, "the module's layout is used elsewhere in this process"
    integrated = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    activated = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    assert integrated._storage is not activated._storage and POOL.tree_count(voxel_layout(config.map)) == 2
    empty = state(integrated)
    assert_same_state(state(activated), empty)
    stats = integrate_all(integrated, frames, integrator)
    activate_every_block(activated)
    voxels, after = integrated.read_blocks(), integrated_state(integrated)
    reference = NewTree(empty, stats, voxels, after, activated.read_blocks())
    integrated.release()
    activated.release()
    return reference


def integrate_all(occupancy_map: OccupancyMap, frames, integrator: DepthIntegrator) -> list[IntegrationStats]:
    """The stats of each frame, timings left out."""
    stats = [integrator.integrate(occupancy_map, depth, K, pose) for depth, pose in frames]
    return [replace(s, input_ms=0.0, mapping_ms=0.0) for s in stats]


def fill(occupancy_map: OccupancyMap, frames, integrator: DepthIntegrator, blocks: int = 600, seed: int = 0) -> None:
    """Integrate the frames, then write 1 into every field of `blocks` random blocks."""
    integrate_all(occupancy_map, frames, integrator)
    rng = np.random.default_rng(seed)
    chosen = np.unique(rng.integers(0, occupancy_map.grid_blocks, size=(blocks, 3)), axis=0)
    data = BlockData.empty(chosen, occupancy_map.block_size)
    for array in data.fields.values():
        array.fill(1)
    occupancy_map.write_blocks(data)


@ti.kernel
def activate_every_block(m: ti.template()):
    for i, j, k in ti.ndrange(m.grid_blocks[0], m.grid_blocks[1], m.grid_blocks[2]):
        ti.activate(m.blocks, [i, j, k])


def state(occupancy_map: OccupancyMap) -> dict:
    """Everything a map holds outside its blocks' voxels."""
    python = {name: getattr(occupancy_map, name) for name in
              ("frame_count", "_stamp", "_warned_out_of_extent", "block_size", "grid_blocks", "shape")}
    dense = {name: getattr(occupancy_map, name).to_numpy() for name in DENSE_FIELDS}
    return {**python, "origin": occupancy_map.origin.tolist(), "active": occupancy_map.num_active_blocks(), **dense}


def integrated_state(occupancy_map: OccupancyMap) -> dict:
    """`state`, but of the touched list only the last frame's blocks, sorted: parallel threads append
    them in an order of their timing, and earlier frames' leftovers behind them follow that order."""
    touched = occupancy_map.touched_list.to_numpy()[: occupancy_map.counters[mapping.TOUCHED_BLOCKS]]
    return {**state(occupancy_map), "touched_list": touched[np.lexsort(touched.T[::-1])]}


def assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def assert_same_voxels(a: BlockData, b: BlockData) -> None:
    assert np.array_equal(a.blocks, b.blocks)
    for name in a.fields:
        assert np.array_equal(a.fields[name], b.fields[name]), name


def test_a_released_map_reads_exactly_as_a_new_one(new_tree, config, integrator, frames) -> None:
    dirty = OccupancyMap(config.map, ELSEWHERE, WORLD_TO_MAP)
    fill(dirty, frames, integrator)
    assert dirty.num_active_blocks() > 100
    dirty.release()
    reused = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    assert reused is dirty  # the same object: its kernels are compiled already
    assert_same_state(state(reused), new_tree.empty)
    # Every block allocated anew holds what a new tree's do, not the 1s written before.
    activate_every_block(reused)
    assert_same_voxels(reused.read_blocks(), new_tree.activated)
    reused.release()


def test_a_reused_map_integrates_the_same_voxels_as_a_new_one(new_tree, config, integrator, frames) -> None:
    dirty = OccupancyMap(config.map, ELSEWHERE, WORLD_TO_MAP)  # the origin is no compiled constant
    fill(dirty, frames[::-1], integrator, seed=1)
    dirty.release()
    reused = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    assert integrate_all(reused, frames, integrator) == new_tree.stats
    assert_same_voxels(reused.read_blocks(), new_tree.voxels)
    assert_same_state(integrated_state(reused), new_tree.integrated)
    reused.release()


def test_reset_clears_a_map_as_a_new_one(new_tree, config, integrator, frames) -> None:
    occupancy_map = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    fill(occupancy_map, frames, integrator, seed=2)
    occupancy_map.reset()
    assert_same_state(state(occupancy_map), new_tree.empty)
    assert integrate_all(occupancy_map, frames, integrator) == new_tree.stats
    assert_same_voxels(occupancy_map.read_blocks(), new_tree.voxels)
    occupancy_map.release()


def test_maps_alive_at_once_never_share_storage(new_tree, config, integrator, frames) -> None:
    first = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    second = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    assert first is not second and first._storage is not second._storage
    fill(first, frames, integrator)
    assert second.num_active_blocks() == 0
    first.release()
    first.release()  # does nothing: the tree is handed out once
    third = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    second.release()
    fourth = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    assert third._storage is first._storage and fourth._storage is second._storage
    assert POOL.tree_count(voxel_layout(config.map)) == 2
    third.release()
    fourth.release()


@pytest.mark.slow
def test_a_reused_map_takes_another_sensor_model_from_its_integrator(new_tree, config, integrator, frames) -> None:
    # The map bakes in only its layout: the same map object, reused, follows whichever integrator
    # feeds it, and the first integrator's compiled kernels still give the first model's voxels.
    other = DepthIntegrator(config.input, config.sensor_model.model_copy(update={"weight_increment": 3}))
    parked = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    parked.release()
    reused = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    second = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    assert reused is parked and POOL.tree_count(voxel_layout(config.map)) == 2
    integrate_all(reused, frames, other)
    integrate_all(second, frames, other)
    voxels = reused.read_blocks()
    assert_same_voxels(voxels, second.read_blocks())
    weights = voxels.fields["depth_weight"]
    assert weights.max() >= 3 and np.all(weights % 3 == 0)  # this model's weight steps, not 2
    second.release()
    reused.reset()
    assert integrate_all(reused, frames, integrator) == new_tree.stats
    assert_same_voxels(reused.read_blocks(), new_tree.voxels)
    reused.release()


def test_a_map_of_a_nearby_layout_takes_the_same_tree_and_keeps_to_its_own_grid(new_tree, config, integrator,
                                                                                frames) -> None:
    nearby = load_config(overrides=NEARBY_LAYOUT).map
    first = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    fill(first, frames, integrator)
    first.release()
    other = OccupancyMap(nearby, ORIGIN, WORLD_TO_MAP)
    assert other is not first, "a parked map's kernels are compiled for its own grid; another layout gets a new object"
    assert other._storage is first._storage
    assert POOL.tree_count(voxel_layout(nearby)) == 2 and other.grid_blocks == (18, 8, 16)
    assert other.num_active_blocks() == 0, "the tree was cleared"
    activate_every_block(other)
    assert other.num_active_blocks() == 18 * 8 * 16  # its own grid's blocks, not the tree's 32 x 16 x 16
    other.release()
    again = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    assert again is first, "the parked map of this layout comes back (no new compile)"
    assert integrate_all(again, frames, integrator) == new_tree.stats
    assert_same_voxels(again.read_blocks(), new_tree.voxels)
    again.release()


def test_a_map_dropped_without_release_gives_its_tree_back(new_tree, config, integrator, frames) -> None:
    dropped = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    fill(dropped, frames, integrator)
    storage = dropped._storage
    del dropped
    gc.collect()
    held = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    taken = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    assert storage in (held._storage, taken._storage) and POOL.tree_count(voxel_layout(config.map)) == 2
    assert_same_state(state(taken), new_tree.empty)
    held.release()
    taken.release()


def test_thirty_maps_made_filled_and_released_keep_resident_memory_flat(new_tree, config, integrator, frames) -> None:
    # Each map gets 1500 of the grid's 2176 blocks (12 MB of voxels) besides the frames' blocks.
    resident, objects = [], set()
    for cycle in range(30):
        occupancy_map = OccupancyMap.around_camera(config.map, frames[0][1], WORLD_TO_MAP)
        fill(occupancy_map, frames, integrator, blocks=1500, seed=cycle)
        occupancy_map.release()
        objects.add(id(occupancy_map))  # stable: the pool keeps the released object
        resident.append(resident_bytes())
    megabytes = [round(r / 2**20, 1) for r in resident]
    print("resident MB after each cycle:", megabytes)
    assert POOL.tree_count(voxel_layout(config.map)) == 2 and len(objects) == 1  # no new tree, compiled once
    # Without the pool every cycle kept its tree and its compiled kernels.
    assert max(resident[5:]) - resident[4] < 16 * 2**20, megabytes
