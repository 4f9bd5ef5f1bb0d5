"""dtd-ros-node on a real ROS 1 master with a 10 Hz synthetic camera: output rate, age of the published depth,
dropped frames, and the node's own time beyond StereoDepth.

    python -m benchmarks.ros_node --label sgm --seconds 30 -- _backend:=sgm _num_disparities:=128
    python -m benchmarks.ros_node --label standin96 --seconds 30 -- _model:=$PWD/out/standin96.onnx

Runs ``dtd_testing.ros1`` (rosmaster, the node under ``/stereo``, the camera) with the ROS 1 Python
(``dtd_testing.ros1.ROS_PYTHON``, the venv .ci/run makes, or ``--ros-python``), 640x480 mono8 pairs of the
synthetic rig at ``--rate`` Hz. Records ``benchmarks/results/ros_node_<machine>_<label>_<date>.json``;
``python -m benchmarks.report`` renders the newest ones into benchmarks/README.md (region ros-node).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from benchmarks.results_file import RESULTS, write_record
from dtd_testing.ros1 import ROS_PYTHON

REPO = Path(__file__).resolve().parents[1]


def summarise(run: dict) -> dict:
    """The figures of one harness run."""
    depth, diag = run["depth"], run["diagnostics"]
    ages = sorted(d["age"] for d in depth)
    received = [d["received"] for d in depth]
    span = received[-1] - received[0] if len(received) > 1 else float("nan")

    def pct(q):
        return ages[min(len(ages) - 1, int(q * len(ages)))] if ages else float("nan")

    return {"frames_sent": run["frames"], "published": len(depth),
            "output_rate_hz": (len(depth) - 1) / span if len(depth) > 1 else float("nan"),
            "age_p50_s": pct(0.5), "age_p90_s": pct(0.9), "age_max_s": ages[-1] if ages else float("nan"),
            "dropped": int(diag.get("dropped", -1)), "failed": int(diag.get("failed", -1)),
            "latency_p50_s": float(diag.get("latency p50 (s)", "nan")),
            "latency_p90_s": float(diag.get("latency p90 (s)", "nan")),
            "node_time_pct": float(diag.get("node time / StereoDepth time (%)", "nan"))}


def render(paths) -> str:
    """Markdown of ros_node_*.json files, one row each."""
    lines = ["| engine | input | output rate (Hz) | age p50 (s) | age p90 (s) | age max (s) | StereoDepth p50 (s) | "
             "dropped / sent | node time beyond StereoDepth |", "|---|---|---|---|---|---|---|---|---|"]
    notes = []
    for p in sorted(paths):
        r = json.loads(Path(p).read_text())
        f = r["summary"]
        lines.append(f"| {r['label']} | {r['rate']:g} Hz, {r['size'][0]}x{r['size'][1]} | {f['output_rate_hz']:.2f} | "
                     f"{f['age_p50_s']:.2f} | {f['age_p90_s']:.2f} | {f['age_max_s']:.2f} | {f['latency_p50_s']:.2f} | "
                     f"{f['dropped']} / {f['frames_sent']} | {f['node_time_pct']:.1f}% |")
        notes.append(f"- `{r['label']}`: {r['machine']['cpu']}, {r['machine']['date'][:10]}, command `{r['command']}`")
    return "\n".join(lines + [""] + notes)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--label", required=True)
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--ros-python", default=str(ROS_PYTHON))
    p.add_argument("--json", help="results path (default benchmarks/results/ros_node_<machine>_<label>_<date>.json)")
    p.add_argument("node", nargs="*", help="the node's private parameters, after --")
    args = p.parse_args(argv)
    from dtd_runtime.bench.latency import machine_info, machine_slug

    done = subprocess.run([args.ros_python, "-m", "dtd_testing.ros1", "--rate", str(args.rate), "--seconds",
                           str(args.seconds), "--settle", "5", "--node", *args.node], cwd=REPO, capture_output=True,
                          text=True, timeout=args.seconds + 300, env={**os.environ, "PYTHONPATH": str(REPO)})
    if done.returncode != 0:
        raise SystemExit(f"ros_node: the harness failed: {done.stderr[-2000:]}")
    run = json.loads(done.stdout.strip().splitlines()[-1])
    summary = summarise(run)
    record = {"label": args.label, "rate": args.rate, "size": run["size"], "node": args.node, "summary": summary,
              "diagnostics": run["diagnostics"], "ages": [d["age"] for d in run["depth"]], "machine": machine_info(),
              "command": "python -m benchmarks.ros_node " + " ".join(argv if argv is not None else
                                                                     sys.argv[1:])}
    from datetime import date

    write_record(record, "ros_node", args.json or RESULTS / f"ros_node_{machine_slug()}_{args.label}_{date.today()}.json")
    print(render([args.json] if args.json else sorted(RESULTS.glob(f"ros_node_{machine_slug()}_{args.label}_*.json"))[-1:]))
    print(f"age samples: median {statistics.median(record['ages']):.2f} s" if record["ages"] else "no depth came back")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
