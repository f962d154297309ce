"""Copy a reproduction's report into the docs: ``python scripts/results_doc.py DIR docs/results.md``.

Writes ``docs/results.md`` (the reproduction's ``report.md`` below ``docs/results_intro.md``, the
hand-written reading of the numbers, when that exists) and its figures to ``docs/results_figures/``,
with the figure links rewritten; the trial table goes to ``docs/runs/results/trials.parquet``.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="an `exdof reproduce` output folder with report.md")
    ap.add_argument("out", type=Path, help="the Markdown to write, e.g. docs/results.md")
    args = ap.parse_args()
    report = args.dir / "report.md"
    if not report.exists():
        raise SystemExit(f"{report} is missing: run `exdof reproduce ... --stage report` first")
    figs = args.out.parent / f"{args.out.stem}_figures"
    if figs.exists():
        shutil.rmtree(figs)
    shutil.copytree(args.dir / "report_figures", figs)
    text = report.read_text().replace("](report_figures/", f"]({figs.name}/")
    text = text.replace(str(args.dir.resolve()) + "/", "DIR/").replace(str(args.dir.resolve()) + "`", "DIR`")
    intro = args.out.parent / f"{args.out.stem}_intro.md"
    if intro.exists():
        text = intro.read_text().rstrip() + "\n\n" + text
    args.out.write_text(text)
    trials = args.dir / "eval" / "all" / "trials.parquet"
    if trials.exists():
        dest = args.out.parent / "runs" / args.out.stem / "trials.parquet"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(trials, dest)
    print(f"wrote {args.out} and {figs}")


if __name__ == "__main__":
    main()
