#!/bin/bash
# sim:0 live at 30 Hz, 640x480, completion on: without the viewer, then with --rerun-save (same machine, back to back).
cd "$(dirname "$0")/../.."
for mode in plain viewer; do
  extra=""; [ $mode = viewer ] && extra="--rerun-save /tmp/vb_$mode.rrd"
  rm -rf /tmp/vb_$mode
  /usr/bin/time -f "%e s wall, %M KB max RSS" .venv/bin/scfusion run sim:0 --rate 30 --no-progress --out /tmp/vb_$mode $extra > /tmp/vb_$mode.log 2>&1
  .venv/bin/python -c "
import json; t=json.load(open('/tmp/vb_$mode/timings.json')); f=t['frames']; p=t['per_frame']; c=t['completion']
print('$mode', f, 'front-end mean %.1f p95 %.1f ms' % (p['mean_ms'], p['p95_ms']), 'submaps', c['submaps'], '(%.2f/s)' % c['per_second'])"
  tail -1 /tmp/vb_$mode.log; grep -i "viewer:" /tmp/vb_$mode.log
done
ls -la /tmp/vb_viewer.rrd
