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
    from exdof.pretrained import pretrained_provenance, pretrained_runs
    from exdof.provenance import sha256_file
    from exdof.train.configs import TrainConfig
    from exdof.train.run import train

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--roles", nargs="+", choices=("vunet", "envnet", "objnet"), default=["vunet", "envnet", "objnet"])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--preset", default="cpu")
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
        for key in ("data", "val_data", "widths", "pool_scales", "roi"):
            if cfg.get(key) is not None:
                cfg[key] = tuple(cfg[key])
        tc = TrainConfig(**cfg)
        tc.validate()
        print(f"{role}: retraining {tc.steps} steps into {tc.out}", flush=True)
        train(tc, device=args.device, progress=True)
        new = json.loads((Path(tc.out) / "metrics.json").read_text())
        old = rec["metrics"] or {}
        # The retrained weights exported as the shipped ones were: the same bytes means the same
        # weights (every metric then matches, not only the validation ones).
        export = args.out / f"{role}.export.safetensors"
        cast_weights(checkpoint_dir(tc.out) / "model.safetensors", export, doc.get("dtype", "float16"))
        same = sha256_file(export) == rec["files"]["model.safetensors"]["sha256"]
        export.unlink()
        result[role] = {"recorded": old, "retrained": new, "export_identical": same}
        print(f"{role}: metric  recorded  retrained")
        for k in sorted(set(old) & set(new) - {"step"}):
            print(f"  {k:12s} {old[k]:.5f}  {new[k]:.5f}")
        print(
            f"{role}: the {doc.get('dtype', 'float16')} export is {'identical to' if same else 'not'} the shipped one"
        )
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "check.json").write_text(json.dumps(result, indent=1))  # after every role


if __name__ == "__main__":
    main()
