"""Retrain shipped weights with their recorded config and compare the metrics with provenance.json:

    python scripts/check_pretrained.py --roles objnet --out /tmp/recheck [--preset cpu]

For each role, the recorded training config (``provenance.json`` -> roles -> config: data, seed,
steps, every setting) is trained again into ``OUT/<role>`` (resumable: rerun after a stop); a
policy trains through the VUNet its config names, or, with ``--through-shipped``, through the
shipped VUNet. Prints the recorded and the new validation metrics side by side and writes them
to ``OUT/check.json``, and whether the retrained weights, exported as the shipped ones were, are the
same bytes. The data must be where the config says (``exdof reproduce`` makes it). A finished run
already in ``OUT/<role>`` (e.g. a link to a reproduction's run) is compared without training.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    from exdof.models.io import cast_weights, checkpoint_dir
    from exdof.models.pretrained import PRETRAINED_PRESET, ROLES, pretrained_provenance, pretrained_runs
    from exdof.provenance import sha256_file
    from exdof.reproduce.bundle import finished_step
    from exdof.train.configs import TrainConfig
    from exdof.train.run import train

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--roles", nargs="+", choices=ROLES, default=list(ROLES))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--preset", default=PRETRAINED_PRESET)
    ap.add_argument("--through-shipped", action="store_true", help="policies train through the shipped VUNet")
    ap.add_argument("--device", default=None)
    args = ap.parse_args()
    doc, runs = pretrained_provenance(args.preset), pretrained_runs(args.preset)
    result = {}
    for role in args.roles:
        rec = doc["roles"].get(role)
        if not rec or not rec.get("config"):
            raise SystemExit(f"{role}: provenance.json records no training config to retrain from")
        cfg = dict(rec["config"])
        missing = [d for d in [*cfg["data"], *(cfg.get("val_data") or [])] if not Path(d).exists()]
        if missing:
            raise SystemExit(f"{role}: the recorded data {missing} is missing; make it with `exdof reproduce`")
        cfg["out"] = str(args.out / role)
        if args.through_shipped and cfg.get("vunet"):
            cfg["vunet"] = str(runs["vunet"])
        elif rec.get("vunet_checkpoint"):  # the very VUNet checkpoint the run trained through
            cfg["vunet"] = rec["vunet_checkpoint"]
        tc = TrainConfig.from_dict(cfg)  # either layout
        steps = tc.optim.steps
        if finished_step(Path(tc.out)) == steps:  # e.g. a link to a reproduction's finished run
            print(f"{role}: {tc.out} is trained ({steps} steps); comparing", flush=True)
        else:
            print(f"{role}: retraining {steps} steps into {tc.out}", flush=True)
            train(tc, device=args.device, progress=True)
        new = json.loads((Path(tc.out) / "metrics.json").read_text())
        old = rec["metrics"] or {}
        sd = _late_sd(Path(tc.out) / "metrics.csv", steps)
        # The retrained weights exported as the shipped ones were: the same bytes means the same
        # weights (every metric then matches, not only the validation ones).
        export = args.out / f"{role}.export.safetensors"
        cast_weights(checkpoint_dir(tc.out) / "model.safetensors", export, doc.get("dtype", "float16"))
        same = sha256_file(export) == rec["files"]["model.safetensors"]["sha256"]
        export.unlink()
        result[role] = {"recorded": old, "retrained": new, "late_sd": sd, "export_identical": same}
        print(f"{role}: metric  recorded  retrained  difference  in sd of the retrain's last quarter")
        for k in sorted(set(old) & set(new) - {"step"}):
            z = f"{(new[k] - old[k]) / sd[k]:+.2f}" if sd.get(k) else "-"
            print(f"  {k:12s} {old[k]:.5f}  {new[k]:.5f}  {new[k] - old[k]:+.5f}  {z}")
        print(
            f"{role}: the {doc.get('dtype', 'float16')} export is {'identical to' if same else 'not'} the shipped one"
        )
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "check.json").write_text(json.dumps(result, indent=1))  # after every role


def _late_sd(csv_path: Path, steps: int) -> dict[str, float]:
    """The noise of a run's validation metrics: their standard deviation over the validations
    of the last quarter of its steps (the run has converged there; what varies is the batches
    and the weights' last moves). A retrain within about 2 of these of the recorded metric
    differs by no more than the run differs from itself."""
    import csv
    import statistics

    vals: dict[str, list[float]] = {}
    with open(csv_path, newline="") as f:
        for row in csv.DictReader(f):
            if row["split"] == "val" and int(row["step"]) > steps * 3 // 4:
                vals.setdefault(row["metric"], []).append(float(row["value"]))
    return {k: statistics.stdev(v) for k, v in vals.items() if len(v) > 1}


if __name__ == "__main__":
    main()
