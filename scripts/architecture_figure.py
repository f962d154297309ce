"""Draw docs/figures/architecture.png: exdof's layers and the imports between its packages, read
from the source by the architecture test's own functions (tests/test_architecture.py), so the
picture is the graph that the test holds.

    python scripts/architecture_figure.py [-o docs/figures/architecture.png]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

ROOT = Path(__file__).resolve().parents[1]
BOX_W = 0.22  # a package's box width, in axes units
#: What each package owns, one line under its name.
OWNS = {
    "exdof.errors": "the exceptions",
    "exdof.provenance": "run provenance",
    "exdof.images": "image files",
    "exdof._version": "",
    "exdof.geometry": "lenses, DualFisheye, VCR, SE(3), UR3e kinematics",
    "exdof.viz": "figures",
    "exdof.data": "dataset format, importers, samples",
    "exdof.sim": "MuJoCo worlds, wheeled robot, UR3e, collection",
    "exdof.models": "VUNet, EnvNet/ObjNet/IL, checkpoints",
    "exdof.train": "configs, the training loop, validation",
    "exdof.control": "Robot, planner, controllers, 2 Hz loop",
    "exdof.hardware": "URArm over RTDE, safety limits, cameras",
    "exdof.eval": "protocols, methods, runner, report",
    "exdof.reproduce": "data -> train -> eval -> report, bundle",
    "exdof.cli": "the exdof command",
    "exdof.assets": "example image, shipped weights",
}


def _architecture():
    spec = importlib.util.spec_from_file_location("test_architecture", ROOT / "tests" / "test_architecture.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["test_architecture"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def package_edges(arch) -> tuple[dict[tuple[str, str], int], tuple[tuple[str, ...], ...]]:
    """``{(importer package, imported package): number of imports}`` between exdof's top-level
    packages (the root facade left out), and the layers."""
    modules = arch.find_modules(ROOT / "src", "exdof")
    edges: dict[tuple[str, str], int] = {}
    for imp in arch.find_imports(modules, "exdof"):
        a, b = (".".join(m.split(".")[:2]) for m in (imp.importer, imp.target))
        if a != b and a != "exdof":
            edges[(a, b)] = edges.get((a, b), 0) + 1
    return edges, arch.LAYERS


def draw(out: Path) -> Path:
    edges, layers = package_edges(_architecture())
    shown = [tuple(p for p in layer if p != "exdof._version") for layer in layers]
    fig, ax = plt.subplots(figsize=(11, 9.5))
    pos: dict[str, tuple[float, float]] = {}
    for row, layer in enumerate(shown):
        for k, name in enumerate(layer):
            x = (k + 1) / (len(layer) + 1)
            pos[name] = (x, row)
            ax.add_patch(
                FancyBboxPatch(
                    (x - BOX_W / 2, row - 0.3),
                    BOX_W,
                    0.6,
                    boxstyle="round,pad=0.01",
                    fc="#e8f0fa",
                    ec="#35608f",
                    lw=1.2,
                )
            )
            ax.text(x, row + 0.1, name.removeprefix("exdof."), ha="center", va="center", fontsize=11, weight="bold")
            ax.text(x, row - 0.13, OWNS.get(name, ""), ha="center", va="center", fontsize=7, color="#333")
        ax.text(-0.02, row, f"L{row}", ha="right", va="center", fontsize=9, color="#777")
    utilities = set(shown[0])
    for (a, b), n in sorted(edges.items()):
        if a not in pos or b not in pos or b in utilities or a == "exdof.cli":
            continue  # the leaf utilities (used everywhere) and the CLI (uses everything): not drawn
        (xa, ya), (xb, yb) = pos[a], pos[b]
        if ya - yb == 1 and xa == xb:  # the layer just below: straight down the middle
            start, end, style = (xa, ya - 0.3), (xb, yb + 0.3), "arc3,rad=0"
        else:  # farther down: an arc beside the column, right for even importer rows, left for odd
            side = 1 if ya % 2 == 0 else -1
            start, end = (xa + side * BOX_W / 2, ya), (xb + side * BOX_W / 2, yb)
            style = f"arc3,rad={-side * (0.12 + 0.035 * (ya - yb))}"
        ax.add_patch(
            FancyArrowPatch(
                start,
                end,
                arrowstyle="-|>",
                mutation_scale=9,
                lw=0.4 + 0.12 * min(n, 15),
                color="#8a3b12",
                alpha=0.6,
                connectionstyle=style,
            )
        )
    ax.set(xlim=(-0.08, 1.02), ylim=(-0.6, len(shown) - 0.4))
    ax.axis("off")
    ax.set_title(
        "exdof: layers (lowest first) and imports between packages (arrow: importer -> imported;\n"
        "width: number of imports; not drawn: imports of the L0 utilities, used everywhere, and the CLI's)",
        fontsize=10,
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", type=Path, default=ROOT / "docs" / "figures" / "architecture.png")
    print(draw(ap.parse_args().out))


if __name__ == "__main__":
    main()
