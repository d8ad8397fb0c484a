"""LeRobot's `lerobot-eval` 0.4.4, unmodified, evaluates a tiny locally saved ACT policy on an h2r
env (`--env.type=h2r`), and h2r's own `h2r eval --policy ws://…` runs the same episodes with the same
policy served by act_server.py; the per-episode outcomes and the success rates must agree.
Usage: compare.py H2R_BINARY OUT_DIR [EPISODES]. Writes OUT_DIR/summary.json; exit 1 on a mismatch."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

h2r_bin, out = sys.argv[1], Path(sys.argv[2])
n = int(sys.argv[3]) if len(sys.argv) > 3 else 2
here = Path(__file__).resolve().parent
out.mkdir(parents=True, exist_ok=True)
env = dict(os.environ, HF_HUB_OFFLINE="1")
py = sys.executable

t0 = time.monotonic()
lr_out = out / "lerobot"
reuse = os.environ.get("H2R_LEROBOT_REUSE") == "1" and (lr_out / "eval_info.json").exists()
if not reuse:
    subprocess.run([py, str(here / "make_policy.py"), str(out / "policy")], check=True, env=env)
    subprocess.run(["rm", "-rf", str(lr_out)], check=True)
    subprocess.run(
        [os.path.join(os.path.dirname(py), "lerobot-eval"), f"--policy.path={out / 'policy'}", "--env.type=h2r",
         "--env.discover_packages_path=h2r", "--env.task=PushBox-v0", f"--eval.n_episodes={n}",
         "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={lr_out}", "--seed=1000"],
        check=True, env=env,
    )
info = json.loads((lr_out / "eval_info.json").read_text())


# lerobot 0.4.4: per_task[i].metrics holds one list entry per episode.
m = info["per_task"][0]["metrics"]
lr_eps = [{"success": s, "max_reward": r} for s, r in zip(m["successes"], m["max_rewards"])]
assert len(lr_eps) == n, f"lerobot-eval ran {len(lr_eps)} episodes, not {n}"
lerobot_s = time.monotonic() - t0

server = subprocess.Popen([py, str(here / "act_server.py"), "--policy", str(out / "policy")], stdout=subprocess.PIPE,
                          text=True, env=env)
try:
    line = ""
    while not line.startswith("listening on "):
        line = server.stdout.readline()
        if not line:
            raise RuntimeError("act_server.py ended before listening")
    port = int(line.split()[-1])
    ours = []
    for k in range(n):
        d = out / f"h2r_seed{1000 + k}"
        subprocess.run([h2r_bin, "eval", "--task", "push_box", "--seed", str(1000 + k), "--episodes", "1",
                        "--policy", f"ws://127.0.0.1:{port}", "--out", str(d), "--overwrite"], check=True,
                       capture_output=True)
        ours.append(json.loads((d / "episodes.jsonl").read_text().splitlines()[0]))
finally:
    server.kill()

rows = []
for k in range(n):
    a, b = lr_eps[k], ours[k]
    rows.append({"seed": 1000 + k, "lerobot_success": bool(a["success"]), "h2r_success": b["success"],
                 "lerobot_max_reward": a.get("max_reward"), "h2r_success_once": b["success_once"],
                 "h2r_failure": b["failure"], "h2r_frames": b["frames"]})
lr_rate = 100.0 * sum(r["lerobot_success"] for r in rows) / n
h2r_rate = 100.0 * sum(r["h2r_success"] for r in rows) / n
same = all(r["lerobot_success"] == r["h2r_success"] and (r["lerobot_max_reward"] > 0) == r["h2r_success_once"]
           for r in rows)
summary = {"episodes": n, "lerobot_pc_success": lr_rate, "h2r_pc_success": h2r_rate, "agree": same, "rows": rows,
           "seconds": round(time.monotonic() - t0, 1), "lerobot_seconds": round(lerobot_s, 1)}
(out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
print(json.dumps(summary, indent=2))
print(f"lerobot-eval {lr_rate:.1f} % vs h2r eval {h2r_rate:.1f} % over {n} episodes: {'agree' if same else 'DIFFER'}")
sys.exit(0 if same else 1)
