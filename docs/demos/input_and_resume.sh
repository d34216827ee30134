#!/bin/bash
# Issue 16 (this session's items) shown end to end; run from the repo root. Prints what each case does.
set -u
cd "$(dirname "$0")/../.."
S=.venv/bin/scfusion
T=$(mktemp -d)
.venv/bin/python - "$T" <<'PY'
import sys; sys.path.insert(0, "tests")
from pathlib import Path
import numpy as np
from test_run_command import write_room_sequence
from test_input_sanity import write_depth_pngs
root = Path(sys.argv[1])
write_room_sequence(root / "room")
write_depth_pngs(write_room_sequence(root / "zeros"), np.zeros_like)
write_depth_pngs(write_room_sequence(root / "metres"), lambda m: np.round(m))  # metres stored as integers
write_room_sequence(root / "long", frames=40)
far = write_room_sequence(root / "far")
for n in (3, 7):
    p = far / "pose" / f"{n}.txt"; pose = np.loadtxt(p); pose[:3, 3] += (1000, 0, 0); np.savetxt(p, pose)
PY
echo "== all-zero depth"; $S run $T/zeros --no-completion --no-progress --out $T/o1 2>&1 | grep -E "WARNING|frames:"
echo "== metres stored as uint16 (read as mm)"; $S run $T/metres --no-completion --no-progress --out $T/o2 2>&1 | grep -E "WARNING.*units|frames:"
echo "== the same with the suggested --depth-scale 1"; $S run $T/metres --no-completion --no-progress --depth-scale 1 --out $T/o3 2>&1 | grep -E "WARNING|frames:"
echo "== two frames 1 km away"; $S run $T/far --no-completion --no-progress --out $T/o4 2>&1 | grep -E "frames:"
echo "== resume: 4 frames, then the rest, against all 10"
$S run $T/room --no-completion --no-progress --out $T/whole > /dev/null 2>&1
$S run $T/room --no-completion --no-progress --frames 4 --out $T/part > /dev/null 2>&1
$S run $T/room --no-progress --resume $T/part --out $T/rest 2>&1 | grep -E "frames:|resuming"
.venv/bin/python - "$T" <<'PY'
import sys, numpy as np
t = sys.argv[1]
for name in ("map_state.npz", "map.npz"):
    a, b = np.load(f"{t}/whole/{name}"), np.load(f"{t}/rest/{name}")
    print(name, "identical to the uninterrupted run:", sorted(a.files) == sorted(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files))
PY
echo "== resume errors"; $S run $T/room --resume $T/rest --out $T/rest 2>&1 | tail -1; $S run $T/room --resume $T/missing --out $T/x 2>&1 | tail -1
echo "== non-UTF-8 names"; SRC=$(printf "$T/scan_\xff"); OUT=$(printf "$T/out_\xfe"); cp -r $T/room "$SRC"
LC_ALL=C.UTF-8 $S run "$SRC" --no-completion --no-progress --out "$OUT" 2>&1 | grep -E "wrote|Traceback|Error"; grep source "$OUT/summary.md"
echo "== a disk without room (a 4 MB tmpfs)"; mkdir -p $T/small && mount -t tmpfs -o size=4m tmpfs $T/small && \
  { $S run $T/room --no-completion --no-progress --out $T/small/run > $T/small.log 2>&1; echo "exit $?"; tail -1 $T/small.log; umount $T/small; }
echo "== frame counts after SIGINT mid-run (40 frames at 4 Hz playback, the signal 11 s after the start)"
$S run $T/long --no-completion --no-progress --rate 4 --out $T/int > /dev/null 2>&1 & PID=$!; sleep 11; kill -INT $PID; wait $PID; echo "exit $?"
.venv/bin/python -c "import json,sys; f=json.load(open('$T/int/timings.json'))['frames']; print(f, 'adds up:', f['received']==sum(f[k] for k in ('integrated','empty','dropped','rejected','skipped')))"
rm -rf "$T"
