"""Per-stage deviation of the torch network from the tensors recorded from the authors' code.

    python -m benchmarks.parity_table [--reference ../shared/reference] [--threads 2] [--out benchmarks/results]
    python -m benchmarks.parity_table --render benchmarks/results/parity_<machine>_<date>.json

Runs the torch network (export.load_model on the reference fixture weights) on both recorded
pairs in both normalisation variants, compares every recorded stage tensor (export.parity, the
same comparison as tests/export/test_model_parity.py), writes
parity_<machine>_<date>.json to --out and prints the markdown table of models/README.md
(``render_table``): per stage group the tolerance the tests apply and the worst deviation.
The reference was recorded with 2 torch threads; float32 sums depend on the split, so other
thread counts may deviate by rounding.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from datetime import date
from pathlib import Path

HERE = Path(__file__).resolve().parent
REFERENCE = Path(os.environ.get("DTD_SHARED", HERE.parent.parent / "shared")) / "reference"
GROUPS = ["encoder features", "projected features", "transformer inputs", "transformer outputs",
          "match probabilities", "nearest-neighbour distances", "masks", "disparity stages (reference units)"]


def measure(reference_dir: Path, threads: int) -> dict:
    """Every recorded stage's max abs deviation: {"rows": [...], "threads", "torch"}."""
    import numpy as np
    import torch

    import export
    from export.config import DTDConfig
    from export.encoder import interpolate_pos_embed
    from export.parity import max_abs_diff, reference_stages, stage_deviations

    torch.set_num_threads(threads)
    reference = np.load(reference_dir / "dtd_reference.npz")
    models = {}

    def model_for(variant: str):
        cfg = DTDConfig(normalization="imagenet" if variant else "none")
        models[variant] = export.load_model(reference_dir / "dino_vits8_random_fp16.pth",
                                            reference_dir / "dtd_head_random.pth", config=cfg).model
        return models[variant]

    rows = list(stage_deviations(reference, reference_stages(model_for, reference)))
    pos = interpolate_pos_embed(models[""].encoder.pos_embed, 47, 79)  # [1, 1 + 47*79, 384]
    rows.append({"group": "encoder features", "name": "dino_pos_embed_interp", "tolerance": 1e-5,
                 "max_abs": max_abs_diff(reference, "dino_pos_embed_interp", pos)})
    return {"rows": rows, "threads": threads, "torch": torch.__version__}


def render_table(result: dict) -> str:
    """Markdown table: per stage group, the tolerance, the worst deviation and where it is."""
    lines = ["| stage | tensors | tolerance | worst measured |", "| --- | ---: | --- | --- |"]
    for group in GROUPS:
        rows = [r for r in result["rows"] if r["group"] == group]
        if not rows:
            continue
        worst = max(rows, key=lambda r: r["max_abs"])
        tol = "exact" if worst["tolerance"] is None else f"{worst['tolerance']:.0e}".replace("e-0", "e-")
        value = "0 (bit-identical)" if worst["max_abs"] == 0 else f"{worst['max_abs']:.2g} (`{worst['name']}`)"
        lines.append(f"| {group} | {len(rows)} | {tol} | {value} |")
    m = result.get("machine", {})
    lines.append(f"\ntorch {result['torch']}, {result['threads']} threads, {m.get('cpu', '?')}, "
                 f"{result.get('date', '?')}. Command: `{result.get('command', '?')}`")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reference", type=Path, default=REFERENCE, help="folder of the reference fixtures")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (recorded with 2)")
    p.add_argument("--out", type=Path, default=HERE / "results", help="folder for the JSON")
    p.add_argument("--render", type=Path, help="only print the table of an existing JSON")
    args = p.parse_args(argv)
    if args.render:
        print(render_table(json.loads(args.render.read_text())))
        return 0
    if not (args.reference / "dtd_reference.npz").is_file():
        print(f"parity_table: error: {args.reference / 'dtd_reference.npz'} not found (--reference)", file=sys.stderr)
        return 2

    from dtd_runtime.bench.latency import machine_info, machine_slug
    from dtd_runtime.io.files import write_bytes_atomic

    result = measure(args.reference, args.threads)
    result.update(machine=machine_info(), date=date.today().isoformat(),
                  command="python -m benchmarks.parity_table" + (f" --threads {args.threads}" if args.threads != 2 else ""))
    out = args.out / f"parity_{machine_slug()}_{result['date']}.json"
    write_bytes_atomic(out, (json.dumps(result, indent=1) + "\n").encode())
    print(render_table(result))
    print(f"\nwritten {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
