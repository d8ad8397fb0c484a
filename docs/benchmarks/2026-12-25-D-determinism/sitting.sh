#!/usr/bin/env bash
set -u
cd /work/main; source scripts/env.sh
ENH=$CARGO_TARGET_DIR/release/h2r; NED=/tmp/h2r_ned_bin; O=/tmp/sit
PIDS=$(pgrep -f "release/h2r eval"); kill -STOP $PIDS; sleep 3
date -u +%FT%TZ > $O/start
for r in 1 2 3 4 5 6 7; do
  $ENH bench physics --json > $O/enh_phys_$r.json 2>/dev/null
  $NED bench physics --json > $O/ned_phys_$r.json 2>/dev/null
  if [ $r -le 3 ]; then MUJOCO_GL=egl ~/.cache/h2r-mj/bin/python /work/shared/bench/peer_mujoco.py --repeats 1 --frames 30 > $O/mj_$r.json 2>$O/mj_$r.err; fi
done
$ENH bench eval --json > $O/enh_eval.json 2>/dev/null
$NED bench eval --json > $O/ned_eval.json 2>/dev/null
date -u +%FT%TZ > $O/end
kill -CONT $PIDS
echo SITTING_DONE
