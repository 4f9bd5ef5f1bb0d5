"""pairs/s of dtd-infer against dtd-batch (1 worker x 2 threads, 2 workers x 1 thread) on the same pairs.

    python -m benchmarks.batch_throughput --pairs 16 --label sgm -- --backend sgm --focal 500 --baseline 0.2
    python -m benchmarks.batch_throughput --pairs 8 --label standin96 -- --model out/standin96.onnx --focal 500 --baseline 0.2

Copies ``--pairs`` pairs (the shared real pairs with GT, repeated, 640x480 at most), runs each command
once in a fresh process into its own folder and times it end to end; dtd-batch's time includes
starting its local Ray cluster, which is also reported alone (``ray_start_s``: ``ray.init`` plus the
first empty dataset). Records benchmarks/results/batch_throughput_<machine>_<label>_<date>.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import cv2

from benchmarks.results_file import RESULTS, write_record

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data" / "stereo"

RAY_START = "import time, ray; t=time.perf_counter(); ray.init(num_cpus=3, include_dashboard=False); " \
            "ray.data.range(1).materialize(); print(time.perf_counter()-t)"


def make_pairs(folder: Path, n: int) -> tuple[Path, Path]:
    cases = sorted(p for p in SHARED.iterdir() if (p / "left.png").is_file())
    left, right = folder / "L", folder / "R"
    left.mkdir(parents=True), right.mkdir(parents=True)
    for i in range(n):
        case = cases[i % len(cases)]
        for side, out in (("left", left), ("right", right)):
            img = cv2.imread(str(case / f"{side}.png"))
            h, w = img.shape[:2]
            scale = min(1.0, 640 / w, 480 / h)
            if scale < 1:
                img = cv2.resize(img, (int(w * scale) // 2 * 2, int(h * scale) // 2 * 2), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(out / f"p{i:03d}.png"), img)
    return left, right


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if done.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(cmd)}: exit {done.returncode}: {done.stderr[-1500:]}")
    return time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=16)
    p.add_argument("--label", required=True)
    p.add_argument("options", nargs="*", help="dtd-infer options shared by every run, after --")
    args = p.parse_args(argv)
    from dtd_runtime.bench.latency import machine_info, machine_slug

    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        left, right = make_pairs(Path(tmp) / "in", args.pairs)
        base = [str(left), str(right), *args.options, "--no-progress"]
        bin_dir = Path(sys.executable).parent
        plans = {"dtd-infer (2 threads)": [str(bin_dir / "dtd-infer"), *base, "--threads", "2"],
                 "dtd-batch 1 worker x 2 threads": [str(bin_dir / "dtd-batch"), *base, "--workers", "1", "--threads", "2"],
                 "dtd-batch 2 workers x 1 thread": [str(bin_dir / "dtd-batch"), *base, "--workers", "2", "--threads", "1"]}
        for i, (name, cmd) in enumerate(plans.items()):
            out = Path(tmp) / f"out{i}"
            seconds = timed([*cmd, "--out-dir", str(out)])
            runs[name] = {"seconds": seconds, "pairs_per_s": args.pairs / seconds,
                          "files": len(list(out.glob("*_disparity.npy")))}
        ray_start = float(subprocess.run([sys.executable, "-c", RAY_START], capture_output=True, text=True,
                                         cwd=REPO).stdout.strip().splitlines()[-1])
    base_s = runs["dtd-infer (2 threads)"]["seconds"]
    for r in runs.values():
        r["overhead_vs_dtd_infer"] = r["seconds"] / base_s - 1
        r["overhead_without_ray_start"] = (r["seconds"] - ray_start) / base_s - 1 if r is not runs[
            "dtd-infer (2 threads)"] else 0.0
    record = {"label": args.label, "pairs": args.pairs, "options": args.options, "runs": runs, "ray_start_s": ray_start,
              "machine": machine_info(), "command": "python -m benchmarks.batch_throughput " + " ".join(
                  argv if argv is not None else sys.argv[1:])}
    path = RESULTS / f"batch_throughput_{machine_slug()}_{args.label}_{date.today()}.json"
    write_record(record, "batch_throughput", path)
    print(render([path]))
    return 0


def render(paths) -> str:
    lines = ["| engine | run | pairs | s | pairs/s | vs dtd-infer | vs dtd-infer, Ray start-up excluded |",
             "|---|---|---|---|---|---|---|"]
    notes = []
    for p in sorted(paths):
        r = json.loads(Path(p).read_text())
        for name, run in r["runs"].items():
            lines.append(f"| {r['label']} | {name} | {r['pairs']} | {run['seconds']:.1f} | {run['pairs_per_s']:.3f} | "
                         f"{100 * run['overhead_vs_dtd_infer']:+.0f}% | {100 * run['overhead_without_ray_start']:+.0f}% |")
        notes.append(f"- `{r['label']}`: {r['machine']['cpu']}, {r['machine']['date'][:10]}, Ray start-up "
                     f"{r['ray_start_s']:.1f} s; command `{r['command']}`")
    return "\n".join(lines + [""] + notes)


if __name__ == "__main__":
    raise SystemExit(main())
