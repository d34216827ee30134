"""The occupancy map's per-frame arithmetic on hand-made frames: the sensor model against a hand
computation, repeatability, bad depth, bad poses, the map's edge, placement."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from scfusion_ti.config import Config, load_config
from scfusion_ti.geometry import intrinsics_matrix, look_at, world_to_map_for_up
from scfusion_ti.kernels import mapping
from scfusion_ti.mapping import DepthIntegrator, OccupancyMap, OutOfExtentWarning
from scfusion_ti.mapping.memory import measured_bytes_per_voxel
from scfusion_ti.mapping.block_data import FIELD_DTYPES
from scfusion_ti.mapping.placement import origin_around_camera
from scfusion_ti.testing.analytic_room import WORLD_UP, box_room
from walk_reference import band_blocks_by_the_general_walk

WIDTH, HEIGHT = 160, 120
K = intrinsics_matrix(577.87 / 4, 577.87 / 4, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
WORLD_TO_MAP = world_to_map_for_up("z")
MAP_TO_WORLD = np.linalg.inv(WORLD_TO_MAP)
ORIGIN = np.array([-3.2, -0.4, -3.2])  # map y (up) from 0.4 m below the floor to above the ceiling


@pytest.fixture(scope="module")
def config() -> Config:
    # A small extent (6.4 x 3.2 x 6.4 m) keeps the module light.
    return load_config(overrides=["map.extent=[6.4, 3.2, 6.4]", "map.below_camera=1.6"])


@pytest.fixture(scope="module")
def occupancy_map(taichi_cpu, config) -> OccupancyMap:
    return OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)


@pytest.fixture(scope="module")
def integrator(config) -> DepthIntegrator:
    return DepthIntegrator(config.input, config.sensor_model)


@pytest.fixture
def fresh_map(occupancy_map) -> OccupancyMap:
    occupancy_map.reset()
    return occupancy_map


def camera_looking_down_map_minus_z(position_in_map: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of a camera at a map-frame position, optical axis along map -z, image
    y along map -y (upright)."""
    camera_to_map = np.eye(4)
    camera_to_map[:3, :3] = np.diag([1.0, -1.0, -1.0])
    camera_to_map[:3, 3] = position_in_map
    return MAP_TO_WORLD @ camera_to_map


def room_frame() -> tuple[np.ndarray, np.ndarray]:
    """A depth frame of the analytic room that stays well inside the small extent."""
    room = box_room()
    pose = look_at(np.array([0.1, 0.0, 1.4]), np.array([1.0, 0.5, 1.0]), WORLD_UP)
    return room.render_depth(pose, K, WIDTH, HEIGHT), pose


def all_fields(occupancy_map: OccupancyMap) -> dict[str, np.ndarray]:
    data = occupancy_map.read_blocks()
    return {"blocks": data.blocks, **data.fields}


def assert_same_maps(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert np.array_equal(a[name], b[name]), name


# --- the sensor model, by hand -------------------------------------------------------------------


def hand_bspline(t: float) -> float:
    if t < -3:
        return 0.0
    if t <= -1:
        return (3 + t) ** 3 / 48
    if t <= 1:
        return 0.5 + t * (9 - t * t) / 24
    if t <= 3:
        return 1 - (3 - t) ** 3 / 48
    return 1.0


def hand_update(measured: float, z: float, voxel: float = 0.05, mu: float = 0.15) -> tuple[float, int]:
    """(log-odds change, weight change) of one observation, from DESIGN.md section 4."""
    sigma = min(max(mu * math.sqrt(z), 0.4 * voxel), 0.7 * voxel)
    x = -(measured - z) / sigma
    evidence = hand_bspline(x) - 0.5 * hand_bspline(x - 3)
    if abs(evidence - 0.5) < 1e-9:
        return 0.0, 0
    p = min(max(evidence, 0.03), 0.97)
    return math.log2(p / (1 - p)), 2


SIGMA = 0.7 * 0.05  # mu sqrt(z) is far above the clamp at these depths
# (name, z - d): where each chosen voxel lies relative to the surface measured at its pixel.
PLACEMENTS = [
    ("far in front", -0.5),
    ("0.5 sigma in front", -0.5 * SIGMA),
    ("at the surface", 0.0),
    ("1.76 sigma behind", 1.76 * SIGMA),
    ("4 sigma behind", 4.0 * SIGMA),
    ("7 sigma behind", 7.0 * SIGMA),
]


def hand_test_frame(occupancy_map: OccupancyMap):
    """A camera looking along map -z and, for each placement, a voxel with a 9x9 depth patch around
    its pixel set so that the voxel lies at that offset from the measured surface (holes elsewhere)."""
    camera_in_map = np.array([0.0, 0.0, 2.6])
    pose = camera_looking_down_map_minus_z(camera_in_map)
    map_to_camera = np.linalg.inv(WORLD_TO_MAP @ pose)
    depth = np.zeros((HEIGHT, WIDTH), np.float32)
    chosen = []
    # One voxel per block along map x, inside its block so that the patch's rays (+-1.5 voxels at
    # this depth) stay in it, and 2 voxels from the block's camera-side face along the view, so that
    # its block is allocated even when it lies 7 sigma behind the surface (rays end at d + mu).
    first_block = occupancy_map.voxel_index(np.array([[-1.0, -0.1, -0.1]]))[0] // 8
    for n, (name, offset) in enumerate(PLACEMENTS):
        index = (first_block + np.array([n, 0, 0])) * 8 + np.array([4, 3, 2])
        centre = occupancy_map.voxel_centers(index[None])[0]
        camera = map_to_camera[:3, :3] @ centre + map_to_camera[:3, 3]
        z = camera[2]
        u = int(np.floor(K[0, 0] * camera[0] / z + K[0, 2] + 0.5))
        v = int(np.floor(K[1, 1] * camera[1] / z + K[1, 2] + 0.5))
        assert 4 <= u < WIDTH - 4 and 4 <= v < HEIGHT - 4
        assert not depth[v - 4 : v + 5, u - 4 : u + 5].any(), "patches must not overlap"
        measured = np.float32(z - offset)
        depth[v - 4 : v + 5, u - 4 : u + 5] = measured
        chosen.append((name, index, float(measured), z))
    return depth, pose, chosen


def test_log_odds_after_one_frame_equal_a_hand_computation(fresh_map, integrator) -> None:
    depth, pose, chosen = hand_test_frame(fresh_map)
    stats = integrator.integrate(fresh_map, depth, K, pose)
    assert stats.integrated and stats.valid_pixels == 6 * 81
    values = fresh_map.read_voxels(np.array([index for _, index, _, _ in chosen]))
    active = {tuple(b) for b in fresh_map.active_blocks()}
    for row, (name, index, measured, z) in enumerate(chosen):
        assert tuple(index // 8) in active, f"{name}: the voxel's block was not allocated"
        change, weight = hand_update(measured, z)
        assert values["log_odds"][row] == pytest.approx(change, abs=1e-4), name
        if name != "at the surface":  # exactly 0.5 there only up to float32 rounding of z
            assert values["depth_weight"][row] == weight, name
    # The literal values the design notes quote, as a check on the hand computation itself.
    assert hand_update(1.0, 0.5)[0] == pytest.approx(-5.015, abs=1e-3)
    assert hand_update(2.0, 2.0 + 1.76 * SIGMA)[0] == pytest.approx(math.log2(0.9035 / 0.0965), abs=2e-3)


def reference_update(measured: np.ndarray, z: np.ndarray, voxel: float = 0.05, mu: float = 0.15):
    """hand_update for arrays: (log-odds change, weight change, x)."""
    sigma = np.clip(mu * np.sqrt(z), 0.4 * voxel, 0.7 * voxel)
    x = (z - measured) / sigma

    def spline(t):
        return np.select(
            [t < -3, t <= -1, t <= 1, t <= 3],
            [0.0, (3 + t) ** 3 / 48, 0.5 + t * (9 - t * t) / 24, 1 - (3 - t) ** 3 / 48],
            1.0,
        )

    evidence = spline(x) - 0.5 * spline(x - 3)
    p = np.clip(evidence, 0.03, 0.97)
    skip = np.abs(evidence - 0.5) < 1e-12
    return np.where(skip, 0.0, np.log2(p / (1 - p))), np.where(skip, 0, 2), x


def test_every_allocated_voxel_matches_a_brute_force_reference(fresh_map, integrator) -> None:
    """Depth stripes one pixel wide: the nearest-pixel rule decides which depth each voxel sees."""
    pose = camera_looking_down_map_minus_z(np.array([0.013, 1.21, 2.6]))
    depth = np.empty((HEIGHT, WIDTH), np.float32)
    depth[:, 0::2], depth[:, 1::2] = 1.93, 2.31
    depth[:, :20] = 0  # a block of holes
    assert not integrator.integrate(fresh_map, depth, K, pose).out_of_extent
    data = fresh_map.read_blocks()
    b = fresh_map.block_size
    local = np.stack(np.meshgrid(*[np.arange(b)] * 3, indexing="ij"), -1).reshape(-1, 3)
    indices = (data.blocks[:, None, :] * b + local[None]).reshape(-1, 3)
    centres = fresh_map.voxel_centers(indices)
    map_to_camera = np.linalg.inv(WORLD_TO_MAP @ pose)
    camera = centres @ map_to_camera[:3, :3].T + map_to_camera[:3, 3]
    z = camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * camera[:, 0] / z + K[0, 2]
        v = K[1, 1] * camera[:, 1] / z + K[1, 2]
    pu, pv = np.floor(u + 0.5), np.floor(v + 0.5)
    seen = (z > 0) & (pu >= 0) & (pu < WIDTH) & (pv >= 0) & (pv < HEIGHT)
    measured = np.zeros(len(z))
    measured[seen] = depth[pv[seen].astype(int), pu[seen].astype(int)]
    seen &= measured > 0
    change, weight, x = reference_update(measured[seen], z[seen])
    # Leave out voxels on a tie that float32 may break either way: half-way between two pixels,
    # exactly at the surface, exactly 6 sigma behind it.
    clear = (np.abs(u[seen] % 1 - 0.5) > 1e-3) & (np.abs(v[seen] % 1 - 0.5) > 1e-3)
    clear &= (np.abs(x) > 1e-3) & (np.abs(x - 6) > 1e-3)
    log_odds = data.fields["log_odds"].reshape(-1)
    weights = data.fields["depth_weight"].reshape(-1).astype(int)
    assert clear.sum() > 20_000
    assert np.allclose(log_odds[seen][clear], change[clear], atol=1e-4)
    assert np.array_equal(weights[seen][clear], weight[clear])
    # Both stripe depths were seen through the nearest-pixel rule, in front of and behind each.
    assert np.unique(measured[seen][weight > 0]).tolist() == [np.float32(1.93), np.float32(2.31)]
    assert np.all(log_odds[~seen] == 0) and np.all(weights[~seen] == 0)


def blocks_along_rays(occupancy_map: OccupancyMap, pose, pixels, z_from, z_to, samples: int = 200) -> set:
    """Blocks holding points sampled densely on each pixel ray between camera depths z_from and z_to."""
    camera_to_map = WORLD_TO_MAP @ pose
    rays = np.c_[pixels, np.ones(len(pixels))] @ np.linalg.inv(K).T  # z = 1
    t = np.linspace(0.0, 1.0, samples)
    depths = z_from[:, None] + (z_to - z_from)[:, None] * t[None]
    points = (depths[..., None] * rays[:, None, :]) @ camera_to_map[:3, :3].T + camera_to_map[:3, 3]
    block_metres = occupancy_map.voxel_size * occupancy_map.block_size
    blocks = np.floor((points.reshape(-1, 3) - occupancy_map.origin) / block_metres)
    return set(map(tuple, np.unique(blocks.astype(int), axis=0)))


def sampled_pixels(stride: int) -> np.ndarray:
    rows = sorted(set(range(0, HEIGHT, stride)) | {HEIGHT - 1})
    cols = sorted(set(range(0, WIDTH, stride)) | {WIDTH - 1})
    u, v = np.meshgrid(cols, rows)
    return np.c_[u.ravel(), v.ravel()]


@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_blocks_are_allocated_along_every_sampled_ray(fresh_map, integrator, config, sparse) -> None:
    depth, pose = room_frame()
    if sparse:  # one measurement per 16 x 16 pixels: no neighbouring ray hides a missed block
        keep = np.zeros_like(depth, bool)
        keep[::16, ::16] = True
        depth = np.where(keep, depth, 0).astype(np.float32)
    integrator.integrate(fresh_map, depth, K, pose)
    active = set(map(tuple, fresh_map.active_blocks()))
    model = config.sensor_model
    band = sampled_pixels(model.allocation_stride)
    band = band[depth[band[:, 1], band[:, 0]] > 0]
    d = depth[band[:, 1], band[:, 0]].astype(np.float64)
    wanted = blocks_along_rays(fresh_map, pose, band, np.maximum(model.ray_start, d - model.mu), d + model.mu)
    free = sampled_pixels(model.free_space_stride)
    free = free[depth[free[:, 1], free[:, 0]] > 0]
    d = depth[free[:, 1], free[:, 0]].astype(np.float64)
    wanted |= blocks_along_rays(fresh_map, pose, free, np.full(len(free), model.ray_start), d + model.mu)
    assert len(wanted) > 20 and wanted <= active
    # Not much more than the rays pass: every allocated block is next to one they pass.
    near = {tuple(np.add(b, o)) for b in wanted for o in np.ndindex(3, 3, 3) for o in [np.subtract(o, 1)]}
    assert active <= near


@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_the_short_segment_walk_touches_the_blocks_of_the_general_walk(fresh_map, integrator, config, sparse) -> None:
    """The surface band's segments take a shortcut past traverse_blocks (at most one face crossed per
    axis); on a room frame it must give exactly the general walk's blocks, many rays crossing 2-3 faces.
    Sparse: one measurement per 7 x 7 pixels, so that no neighbouring ray hides a wrong block."""
    depth, pose = room_frame()
    if sparse:
        keep = np.zeros_like(depth, bool)
        keep[::7, ::7] = True
        depth = np.where(keep, depth, 0).astype(np.float32)
    integrator.integrate(fresh_map, depth, K, pose)
    listed = fresh_map.touched_list.to_numpy()
    band = {tuple(row[:3]) for row in listed[: fresh_map.counters[mapping.SURFACE_BLOCKS]]}
    model = config.sensor_model
    camera_to_map = WORLD_TO_MAP @ pose
    block = fresh_map.voxel_size * fresh_map.block_size
    pixel_to_grid = camera_to_map[:3, :3] @ np.linalg.inv(K) / block
    camera = (camera_to_map[:3, 3] - fresh_map.origin) / block
    frame = mapping.frame_parameters(pixel_to_grid, camera, np.eye(3), np.zeros(3), model.ray_start, model.mu)
    band_blocks_by_the_general_walk(fresh_map, integrator.processed_depth(), frame, model.allocation_stride,
                                     fresh_map.next_touch_stamp())
    walked = fresh_map.touched_list.to_numpy()[: fresh_map.counters[mapping.TOUCHED_BLOCKS]]
    assert band == {tuple(row[:3]) for row in walked} and len(band) > 20
    # The shortcut is exercised: segments whose ends lie 2 or 3 faces apart.
    pixels = sampled_pixels(model.allocation_stride)
    d = depth[pixels[:, 1], pixels[:, 0]].astype(np.float64)
    pixels, d = pixels[d > 0], d[d > 0]
    rays = np.c_[pixels, np.ones(len(pixels))] @ pixel_to_grid.T
    ends = [np.floor(camera + z[:, None] * rays) for z in (np.maximum(model.ray_start, d - model.mu), d + model.mu)]
    assert np.count_nonzero(np.abs(ends[1] - ends[0]).sum(axis=1) >= 2) > (20 if sparse else 100)


def test_a_frame_integrated_twice_doubles_every_unclamped_change(fresh_map, integrator) -> None:
    depth, pose = room_frame()
    integrator.integrate(fresh_map, depth, K, pose)
    once = all_fields(fresh_map)
    integrator.integrate(fresh_map, depth, K, pose)
    twice = all_fields(fresh_map)
    assert np.array_equal(once["blocks"], twice["blocks"])
    observed = once["depth_weight"] > 0
    assert observed.sum() > 10_000
    assert np.array_equal(twice["log_odds"][observed], 2 * once["log_odds"][observed])
    assert np.array_equal(twice["depth_weight"], 2 * once["depth_weight"])
    assert np.all(twice["log_odds"][~observed] == 0)
    # Both signs of evidence are present, so the doubling is checked on free and occupied voxels.
    assert (once["log_odds"] > 0).sum() > 1000 and (once["log_odds"] < 0).sum() > 1000


def test_new_blocks_are_never_completed(fresh_map, integrator) -> None:
    depth, pose = room_frame()
    integrator.integrate(fresh_map, depth, K, pose)
    fields = all_fields(fresh_map)
    assert len(fields["blocks"]) > 0
    assert np.all(fields["completion_stamp"] == -1)
    assert np.all(fields["label"] == 0) and np.all(fields["label_weight"] == 0) and np.all(fields["naive_label"] == 0)


# --- bad input -------------------------------------------------------------------------------------

BAD_VALUES = np.array([np.nan, np.inf, -np.inf, -1.0, 0.0, 0.05, 7.0, -0.0], np.float32)


def test_input_processing_makes_every_unusable_depth_a_hole(integrator, config, rng) -> None:
    depth = rng.uniform(-1.0, 6.0, (HEIGHT, WIDTH)).astype(np.float32)
    depth.ravel()[rng.choice(depth.size, 500, replace=False)] = rng.choice(BAD_VALUES, 500)
    # A map of its own: depth up to 6 m sees beyond the extent, which spends the map's one warning.
    scratch = OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OutOfExtentWarning)
        integrator.integrate(scratch, depth, K, camera_looking_down_map_minus_z(np.array([0.0, 1.2, 0.0])))
    scratch.release()
    low, high = config.input.depth_min, config.input.depth_max
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(depth) & (depth >= low) & (depth <= high)
    assert np.array_equal(integrator.processed_depth(), np.where(usable, depth, 0).astype(np.float32))


def test_bad_depth_values_change_nothing(fresh_map, integrator, rng) -> None:
    depth, pose = room_frame()
    integrator.integrate(fresh_map, depth, K, pose)
    before = all_fields(fresh_map)
    garbage = rng.choice(BAD_VALUES, size=depth.shape).astype(np.float32)
    stats = integrator.integrate(fresh_map, garbage, K, pose)
    assert stats.integrated and stats.valid_pixels == 0 and stats.touched_blocks == 0
    assert_same_maps(before, all_fields(fresh_map))


def test_bad_values_in_a_frame_act_as_holes(fresh_map, integrator, rng) -> None:
    depth, pose = room_frame()
    spoiled = rng.random(depth.shape) < 0.2
    with_holes = np.where(spoiled, 0, depth).astype(np.float32)
    with_garbage = np.where(spoiled, rng.choice(BAD_VALUES, size=depth.shape), depth).astype(np.float32)
    integrator.integrate(fresh_map, with_holes, K, pose)
    reference = all_fields(fresh_map)
    fresh_map.reset()
    integrator.integrate(fresh_map, with_garbage, K, pose)
    assert_same_maps(reference, all_fields(fresh_map))


@pytest.mark.parametrize("problem", ["nan", "inf", "not rigid"])
def test_an_unusable_pose_is_rejected_and_changes_nothing(fresh_map, integrator, problem) -> None:
    depth, pose = room_frame()
    integrator.integrate(fresh_map, depth, K, pose)
    before, frames = all_fields(fresh_map), fresh_map.frame_count
    bad = pose.copy()
    if problem == "nan":
        bad[0, 3] = np.nan
    elif problem == "inf":
        bad[:] = -np.inf
    else:
        bad[:3, :3] *= 2.0
    stats = integrator.integrate(fresh_map, depth, K, bad)
    assert not stats.integrated and stats.rejected
    assert fresh_map.frame_count == frames
    assert_same_maps(before, all_fields(fresh_map))


def test_the_map_edge_warns_once_and_only_what_is_inside_is_written(fresh_map, integrator) -> None:
    # 0.3 m inside the +x face of the extent, looking out along +x at a wall 4 m away.
    eye_map = np.array([2.9, 0.0, 0.0])
    pose = MAP_TO_WORLD @ np.array([[0, 0, 1, eye_map[0]], [0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])
    depth = np.full((HEIGHT, WIDTH), 4.0, np.float32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        results = [integrator.integrate(fresh_map, depth, K, pose) for _ in range(3)]
        # The camera itself outside the extent, looking back in: rays enter the grid from outside.
        outside = MAP_TO_WORLD @ np.array([[0, 0, -1, 4.0], [0, -1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1.0]])
        results.append(integrator.integrate(fresh_map, np.full((HEIGHT, WIDTH), 3.0, np.float32), K, outside))
    assert sum(issubclass(w.category, OutOfExtentWarning) for w in caught) == 1
    assert all(r.integrated and r.out_of_extent for r in results)
    blocks = fresh_map.active_blocks()
    assert len(blocks) > 0 and np.all((blocks >= 0) & (blocks < np.array(fresh_map.grid_blocks)))
    # Free space between the first camera and the extent's face is carved.
    ahead = fresh_map.voxel_index(np.array([[3.1, 0.01, 0.01]]))
    values = fresh_map.read_voxels(ahead)
    assert values["depth_weight"][0] > 0 and values["log_odds"][0] < 0


# --- placement -----------------------------------------------------------------------------------


@pytest.mark.parametrize("camera", [(0.0, 0.0, 0.0), (1.234, 1.55, -7.777), (-3.01, -0.3, 12.6)])
def test_the_extent_is_placed_around_the_first_camera(camera) -> None:
    settings = Config().map
    camera = np.asarray(camera)
    origin = origin_around_camera(settings, camera)
    block = settings.block_metres
    extent = np.asarray(settings.grid_blocks) * block
    assert np.allclose(origin / block, np.round(origin / block), atol=1e-9)
    # Height 0 is a whole number of voxels above the origin, in floating point as computed.
    assert np.floor((0.0 - origin[1]) / settings.voxel_size) == np.round(-origin[1] / settings.voxel_size)
    centre = origin + extent / 2
    assert abs(centre[0] - camera[0]) <= block / 2 + 1e-9 and abs(centre[2] - camera[2]) <= block / 2 + 1e-9
    below = camera[1] - origin[1]
    assert settings.below_camera - 1e-9 <= below < settings.below_camera + block


def test_measured_memory_per_voxel_is_the_stored_bytes_and_within_16(occupancy_map) -> None:
    stored = sum(np.dtype(dtype).itemsize for dtype in FIELD_DTYPES.values())  # 15 bytes
    measured = measured_bytes_per_voxel(occupancy_map.block_size)
    assert 0.95 * stored <= measured <= 16.0


def test_a_map_that_cannot_fit_is_named_with_its_numbers_before_any_allocation(taichi_cpu) -> None:
    from scfusion_ti.errors import UserError
    from scfusion_ti.mapping.memory import estimated_map_bytes, map_size_problem

    fine = Config().map
    assert map_size_problem(fine.voxel_size, fine.block_size, fine.grid_blocks, budget_bytes=2**30) is None
    # 0.005 m: 1000x the blocks and voxels of 0.05 m; a 7 x 7 x 3 m scan alone is 150 / 0.005^3 voxels.
    small = load_config(overrides=["map.voxel_size=0.005"]).map
    needed = estimated_map_bytes(small.voxel_size, small.block_size, small.grid_blocks)
    assert needed >= 15 * 150 / 0.005**3
    problem = map_size_problem(small.voxel_size, small.block_size, small.grid_blocks, budget_bytes=needed - 1)
    assert "GiB" in problem and "--set map.voxel_size" in problem
    assert map_size_problem(small.voxel_size, small.block_size, small.grid_blocks, budget_bytes=needed) is None
    huge = load_config(overrides=["map.extent=[1e9, 1e9, 1e9]"]).map
    assert "2^31" in map_size_problem(huge.voxel_size, huge.block_size, huge.grid_blocks, budget_bytes=2**60)
    with pytest.raises(UserError, match="config: map: .*2\\^31"):
        OccupancyMap(huge, ORIGIN, WORLD_TO_MAP)
