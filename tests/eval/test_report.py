"""The evaluation report: loading, statistics, the paper's tables and the Markdown with figures."""

from __future__ import annotations

import json
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from exdof.eval.report import (
    PAPER_TABLE_I,
    PAPER_TABLE_II,
    bootstrap_ci,
    load_trials,
    summarize,
    write_report,
)

PAPER = Path(__file__).resolve().parents[2].parent / "shared" / "paper" / "ex-dof.tex"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _group(
    protocol: str,
    method: str,
    data: str,
    family: str,
    e_p,
    e_r=None,
    success=None,
    *,
    world: str | None = None,
    trial0: int = 0,
    recording=None,
) -> dict[str, list]:
    """Rows of one group with every schema column; ``success`` defaults to e_p < 5 cm."""
    e_p = [float(v) for v in e_p]
    n = len(e_p)
    e_r = [0.05] * n if e_r is None else [float(v) for v in e_r]
    success = [v < 0.05 for v in e_p] if success is None else [bool(v) for v in success]
    world = world or ("arm/0" if family == "sim" else "heldout/0")
    obj = protocol == "object-reaching"
    rng = np.random.default_rng(len(method) + n)
    return {
        "protocol": [protocol] * n,
        "method": [method] * n,
        "data": [data] * n,
        "world": [world] * n,
        "family": [family] * n,
        "trial": list(range(trial0, trial0 + n)),
        "seed": [100 + i for i in range(n)],
        "start_joints": [list(rng.normal(size=6)) for _ in range(n)],
        "goal_joints": [list(rng.normal(size=6)) for _ in range(n)],
        "start_pose": [list(np.eye(4).ravel()) for _ in range(n)],
        "target_pose": [list(np.eye(4).ravel()) for _ in range(n)],
        "init_e_p": list(np.linspace(0.05, 0.5, n)),
        "init_e_r": list(np.linspace(0.1, 1.2, n)),
        "e_p": e_p,
        "e_r": e_r,
        "best_step": [5] * n,
        "final_e_p": [v * 1.1 for v in e_p],
        "final_e_r": [v * 1.1 for v in e_r],
        "success": success,
        "steps": [10 + i for i in range(n)],
        "stuck": [i % 4 == 0 for i in range(n)],
        "time": [2.0] * n,
        "sim_time": [5.0] * n,
        "object": ["box" if obj else ""] * n,
        "dx": [0.01 * i if obj else float("nan") for i in range(n)],
        "dy": [-0.01 * i if obj else float("nan") for i in range(n)],
        "recording": list(recording) if recording is not None else [""] * n,
    }


_STRINGS = ("protocol", "method", "data", "world", "family", "object", "recording", "stuck_reason")
_INTS = ("trial", "seed", "best_step", "steps")
_BOOLS = ("success", "stuck")
_LISTS = ("start_joints", "goal_joints", "start_pose", "target_pose", "chosen")


def _type(name: str) -> pa.DataType:
    if name in _STRINGS:
        return pa.string()
    if name in _INTS:
        return pa.int64()
    if name in _BOOLS:
        return pa.bool_()
    return pa.list_(pa.float64()) if name in _LISTS else pa.float64()


def _write(path: Path, *groups: dict[str, list]) -> Path:
    """``path/trials.parquet`` with the rows of ``groups``, in the runner's schema."""
    cols = {k: [v for g in groups for v in g[k]] for k in groups[0]}
    schema = pa.schema([(k, _type(k)) for k in cols])
    path.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pydict(cols, schema=schema), path / "trials.parquet")
    return path


def _strip(path: Path, value: float) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path / "strip.png", np.full((8, 24, 3), value))
    (path / "episode.json").write_text(json.dumps({"steps": 3}))
    return path / "strip.png"


# --- loading ---------------------------------------------------------------------------------


def test_load_trials_columns_from_dir_and_file(tmp_path):
    run = _write(tmp_path / "run", _group("pose-reaching", "envnet", "gs+", "sim", [0.01, 0.2, 0.03]))
    cols = load_trials(run)
    again = load_trials(run / "trials.parquet")
    assert set(cols) == set(again)
    assert cols["start_joints"].shape == (3, 6) and cols["start_joints"].dtype == np.float64
    assert cols["target_pose"].shape == (3, 16)
    np.testing.assert_array_equal(cols["target_pose"][1].reshape(4, 4), np.eye(4))
    assert cols["success"].dtype == bool and cols["success"].tolist() == [True, False, True]
    assert cols["trial"].dtype == np.int64 and cols["trial"].tolist() == [0, 1, 2]
    assert cols["method"].tolist() == ["envnet"] * 3
    assert np.isnan(cols["dx"]).all()
    np.testing.assert_array_equal(cols["e_p"], again["e_p"])


def test_load_trials_missing_says_what_to_run(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"trials\.parquet.*run the evaluation"):
        load_trials(tmp_path)
    with pytest.raises(FileNotFoundError, match="run the evaluation"):
        load_trials(tmp_path / "nowhere" / "trials.parquet")
    with pytest.raises(FileNotFoundError):
        write_report(tmp_path / "empty")


# --- statistics ------------------------------------------------------------------------------


def test_bootstrap_ci_properties():
    s10 = np.array([True] * 7 + [False] * 3)
    lo, hi = bootstrap_ci(s10)
    assert 0.0 <= lo <= 0.7 <= hi <= 1.0 and lo < hi
    assert bootstrap_ci(s10, seed=3) == bootstrap_ci(s10, seed=3)
    s1000 = np.repeat(s10, 100)
    lo2, hi2 = bootstrap_ci(s1000)
    assert lo2 <= 0.7 <= hi2
    assert hi2 - lo2 < (hi - lo) / 3  # about 1/sqrt(100) of the width
    assert abs((hi2 - lo2) - 2 * 1.96 * np.sqrt(0.21 / 1000)) < 0.01  # the normal approximation
    assert bootstrap_ci(np.ones(20, dtype=bool)) == (1.0, 1.0)
    assert bootstrap_ci(np.zeros(5, dtype=bool)) == (0.0, 0.0)
    assert all(np.isnan(bootstrap_ci(np.array([], dtype=bool))))
    lo90, hi90 = bootstrap_ci(s1000, level=0.9)
    assert lo2 <= lo90 and hi90 <= hi2
    with pytest.raises(ValueError):
        bootstrap_ci(s10, level=1.5)


def test_summarize_values_and_thresholds(tmp_path):
    # 10 trials with e_p just either side of 1, 2 and 5 cm and e_r either side of 0.1 rad.
    e_p = [0.0099, 0.0101, 0.0199, 0.0201, 0.0301, 0.0499, 0.0499, 0.0501, 0.08, 0.3]
    e_r = [0.0999, 0.1001, 0.05, 0.05, 0.2, 0.0999, 0.1001, 0.01, 0.01, 0.5]
    success = [v < 0.05 for v in e_p]
    assert sum(success) == 7
    run = _write(tmp_path, _group("pose-reaching", "envnet", "gs+", "sim", e_p, e_r, success))
    (s,) = summarize(load_trials(run))
    assert (s["protocol"], s["method"], s["data"], s["family"], s["n"]) == ("pose-reaching", "envnet", "gs+", "sim", 10)
    assert s["sr"] == pytest.approx(0.7)
    assert s["sr_lo"] <= 0.7 <= s["sr_hi"]
    assert s["e_p_mean"] == pytest.approx(np.mean(e_p)) and s["e_p_std"] == pytest.approx(np.std(e_p))
    assert s["e_r_mean"] == pytest.approx(np.mean(e_r)) and s["e_r_std"] == pytest.approx(np.std(e_r))
    assert s["sr_1cm"] == pytest.approx(0.1)
    assert s["sr_2cm"] == pytest.approx(0.3)
    # e_p < 5 cm and e_r < 0.1: trials 0, 2, 3, 5 (not 1, 4, 6).
    assert s["sr_5cm_0p1rad"] == pytest.approx(0.4)
    assert s["stuck_rate"] == pytest.approx(0.3)  # trials 0, 4, 8
    assert s["steps_mean"] == pytest.approx(14.5)
    assert s["time_mean"] == pytest.approx(2.0)


def test_summarize_groups_and_single_trial(tmp_path):
    run = _write(
        tmp_path,
        _group("pose-reaching", "envnet", "gs+", "sim", [0.01, 0.02]),
        _group("pose-reaching", "envnet", "gs+", "heldout", [0.2]),
        _group("pose-reaching", "il", "arm", "sim", [0.01, 0.09, 0.1]),
        _group("object-reaching", "full", "gs+", "sim", [0.04]),
    )
    cols = load_trials(run)
    rows = summarize(cols)
    keys = [(r["protocol"], r["method"], r["data"], r["family"]) for r in rows]
    assert keys == sorted(keys) and len(keys) == 4
    single = next(r for r in rows if r["family"] == "heldout")
    assert single["n"] == 1 and single["sr"] == 0.0 and single["e_p_std"] == 0.0
    assert (single["sr_lo"], single["sr_hi"]) == (0.0, 0.0)
    assert single["e_p_mean"] == pytest.approx(0.2)
    by_method = summarize(cols, by=("method",))
    assert [(r["method"], r["n"]) for r in by_method] == [("envnet", 3), ("full", 1), ("il", 3)]
    assert set(by_method[0]) >= {"method", "n", "sr", "sr_lo", "sr_hi", "sr_1cm", "sr_2cm", "sr_5cm_0p1rad"}
    assert "protocol" not in by_method[0]
    assert next(r for r in by_method if r["method"] == "il")["sr"] == pytest.approx(1 / 3)
    with pytest.raises(KeyError, match="nonexistent"):
        summarize(cols, by=("nonexistent",))


# --- the paper's numbers ---------------------------------------------------------------------


def _tex_rows(tex: str, label: str) -> list[list[str]]:
    body = tex[tex.index(label) :]
    body = body[body.index(r"\begin{tabular}") : body.index(r"\end{tabular}")]
    rows = []
    for line in body.splitlines():
        cells = [c.strip() for c in line.replace(r"\hline", "").strip().rstrip("\\").split("&")]
        cells = [re.sub(r"\\bf\{(.*)\}$", r"\1", c).replace("$", "").replace("^", "") for c in cells]
        if len(cells) >= 7 and re.fullmatch(r"\d+", cells[-6]):
            rows.append(cells)
    return rows


def _cells(p) -> list[str]:
    d = p.e_p_digits
    return [str(p.sr), f"{p.e_p_mean:.{d}f} ({p.e_p_std:.{d}f})", f"{p.e_r_mean:.2f} ({p.e_r_std:.2f})"]


def test_paper_constants_known_values():
    mpc = PAPER_TABLE_I[("envnet", "gs+")]
    assert mpc["sim"].sr == 89 and mpc["sim"].e_p_mean == 3.1 and mpc["sim"].e_r_std == 0.13
    assert mpc["real"].sr == 90 and (mpc["real"].e_p_mean, mpc["real"].e_p_std) == (3.5, 6.1)
    assert PAPER_TABLE_I[("ro", "gs-")]["real"].e_p_mean == 16 and PAPER_TABLE_I[("ro", "gs-")]["real"].e_p_digits == 0
    assert len(PAPER_TABLE_I) == 9
    assert PAPER_TABLE_II["full"]["sim"].sr == 65 and PAPER_TABLE_II["envnet"]["real"].sr == 54


@pytest.mark.skipif(not PAPER.is_file(), reason="the paper's source is not checked out beside the repo")
def test_paper_constants_match_the_tex():
    tex = PAPER.read_text()
    rows = _tex_rows(tex, r"\label{tab:result-rp}")
    keys = [(m, d) for m in ("ro", "il", "envnet") for d in ("gs-", "arm", "gs+")]
    assert len(rows) == 9
    for (m, d), cells in zip(keys, rows, strict=True):
        assert cells[1].replace("GS", "gs").replace("Arm", "arm") == d
        assert cells[2:] == _cells(PAPER_TABLE_I[(m, d)]["sim"]) + _cells(PAPER_TABLE_I[(m, d)]["real"])
    rows = _tex_rows(tex, r"\label{tab:result-obj}")
    assert [r[0] for r in rows] == ["Ours (EnvNet)", "Ours (Full)"]
    for m, cells in zip(("envnet", "full"), rows, strict=True):
        assert cells[1:] == _cells(PAPER_TABLE_II[m]["sim"]) + _cells(PAPER_TABLE_II[m]["real"])


# --- the report ------------------------------------------------------------------------------


def _table_lines(md: str, heading: str) -> list[str]:
    part = md[md.index(heading) :]
    part = part[: part.index("\n## ", 1)] if "\n## " in part[1:] else part
    return [ln for ln in part.splitlines() if ln.startswith("| ") and "---" not in ln]


def _images(md: str, out: Path) -> list[Path]:
    return [out.parent / p for p in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)]


def test_write_report_tables_figures_and_strip(tmp_path):
    run = tmp_path / "run"
    groups = []
    for method in ("envnet", "il", "ro"):  # written out of the paper's order on purpose
        for data in ("gs+", "arm", "gs-"):
            groups.append(_group("pose-reaching", method, data, "sim", [0.03, 0.2, 0.04], trial0=10))
            groups.append(_group("pose-reaching", method, data, "heldout", [0.3, 0.2], trial0=10))
    # The main method with 10 trials of which 7 succeed, e_p 3.1 cm each for the successes.
    e_p = [0.031] * 7 + [0.2] * 3
    _strip(run / "rec" / "il_0", 0.2)
    _strip(run / "rec" / "envnet_2", 0.4)
    _strip(run / "rec" / "envnet_1", 0.9)
    groups.append(_group("pose-reaching", "il", "arm", "sim", [0.01], world="arm/1", recording=["rec/il_0"]))
    groups.append(
        _group(
            "pose-reaching",
            "envnet",
            "gs+",
            "sim",
            e_p,
            world="arm/2",
            recording=["", "rec/envnet_2", "rec/envnet_1"] + [""] * 7,
        )
    )
    # envnet_1 comes after envnet_2 in the file but first in trial order: it must be the example
    # (not il_0, of trial 0, whose method is not the protocol's main one).
    groups[-1]["trial"] = [5, 2, 1, 3, 4, 6, 7, 8, 9, 10]
    groups.append(_group("pose-reaching", "mystery", "gs+", "sim", [0.02]))
    groups.append(_group("pose-reaching", "still", "", "sim", [0.3, 0.25]))
    groups.append(_group("pose-reaching", "oracle", "", "sim", [0.001, 0.003]))
    groups.append(_group("object-reaching", "full", "gs+", "sim", [0.03, 0.06, 0.01, 0.02]))
    groups.append(_group("object-reaching", "envnet", "gs+", "sim", [0.08, 0.09]))
    _write(run, *groups)

    out = write_report(run)
    assert out == run / "report.md"
    md = out.read_text()
    assert "pose-reaching**: 61 trials" in md and "object-reaching**: 6 trials" in md

    rows = _table_lines(md, "## Table I")
    labels = [r.split("|")[1].strip() for r in rows[1:]]
    data = [r.split("|")[2].strip() for r in rows[1:]]
    assert labels == ["RO", "", "", "IL", "", "", "MPC", "", "", "oracle", "still", "mystery"]
    assert data == ["GS⁻", "Arm", "GS⁺"] * 3 + ["—", "—", "GS⁺"]
    header = [c.strip() for c in rows[0].split("|")[1:-1]]
    assert header[2].startswith("Sim SR") and header[6].startswith("Held-out SR") and header[10] == "Paper Sim SR %"
    mpc_gsp = [c.strip() for c in rows[9].split("|")[1:-1]]
    # Ours: the 3 + 10 sim trials of envnet gs+ (2 + 7 successes), then the held-out pair, then the paper.
    assert mpc_gsp[2].startswith("69 [") and mpc_gsp[5] == "13"
    assert mpc_gsp[6].startswith("0 [0, 0]") and mpc_gsp[7] == "25.0 (5.0)" and mpc_gsp[9] == "2"
    assert mpc_gsp[10:] == ["89", "3.1 (2.6)", "0.06 (0.13)", "90", "3.5 (6.1)", "0.11 (0.23)"]
    ro_gsm = [c.strip() for c in rows[1].split("|")[1:-1]]
    assert ro_gsm[10:] == ["44", "7.1 (5.4)", "0.32 (0.24)", "19", "16 (11)", "0.53 (0.41)"]
    oracle = [c.strip() for c in rows[10].split("|")[1:-1]]
    assert oracle[2].startswith("100 [100, 100]") and oracle[3] == "0.2 (0.1)" and oracle[6:] == [""] * 10

    rows2 = _table_lines(md, "## Table II")
    assert [r.split("|")[1].strip() for r in rows2[1:]] == ["Ours (EnvNet)", "Ours (Full)"]
    full = [c.strip() for c in rows2[2].split("|")[1:-1]]
    assert full[1].startswith("75 [") and full[2] == "3.0 (1.9)" and full[4] == "4"
    assert full[5:] == ["65", "5.9 (6.4)", "0.15 (0.12)", "90", "3.6 (5.0)", "0.14 (0.27)"]

    strict = _table_lines(md, "## Stricter rates")
    oracle_row = next(r for r in strict if r.startswith("| oracle "))
    assert [c.strip() for c in oracle_row.split("|")[4:9]] == ["2", "100.0", "100.0", "100.0", "100.0"]
    full_row = next(r for r in strict if r.startswith("| full "))
    # e_p 3, 6, 1, 2 cm: below 1 cm none (1 cm is not < 1 cm), below 2 cm one, below 5 cm three.
    assert [c.strip() for c in full_row.split("|")[5:8]] == ["0.0", "25.0", "75.0"]

    images = _images(md, out)
    assert len(images) == 4  # (a), (b), (c) and one example strip (object reaching has no recording)
    for p in images:
        assert p.parent == run / "report_figures" and p.suffix == ".png"
        assert p.read_bytes()[:8] == PNG_MAGIC
    example = run / "report_figures" / "example_pose-reaching.png"
    assert example in images
    assert example.read_bytes() == (run / "rec" / "envnet_1" / "strip.png").read_bytes()
    assert "object-reaching: no recorded episode" in md


def test_object_only_single_method_no_recordings(tmp_path):
    run = _write(tmp_path / "run", _group("object-reaching", "full", "gs+", "heldout", [0.04]))
    out = write_report(run / "trials.parquet", tmp_path / "elsewhere" / "obj.md")
    md = out.read_text()
    assert "Table I:" not in md and "## Table II" in md
    rows = _table_lines(md, "## Table II")
    assert [c.strip() for c in rows[1].split("|")[1:6]] == [
        "Ours (Full)",
        "100 [100, 100]",
        "4.0 (0.0)",
        "0.05 (0.00)",
        "1",
    ]
    assert "Held-out SR" in rows[0] and "| Sim SR" not in rows[0]
    images = _images(md, out)
    assert len(images) == 3 and all(p.is_file() and p.parent.name == "obj_figures" for p in images)
    assert "no recorded episode" in md


def test_table_ii_one_row_per_data(tmp_path):
    # A recording given by absolute path (as when several run folders are combined) is found too.
    strip = _strip(tmp_path / "other_run" / "rec" / "x", 0.7)
    _write(
        tmp_path,
        _group("pose-reaching", "envnet", "gs+", "sim", [0.02, 0.07], recording=[str(strip.parent), ""]),
        _group("object-reaching", "full", "gs+", "sim", [0.02, 0.07]),
        _group("object-reaching", "full", "arm", "sim", [0.02]),
    )
    md = write_report(tmp_path).read_text()
    assert "## Table I" in md
    rows = _table_lines(md, "## Table II")
    cells = [[c.strip() for c in r.split("|")[1:-1]] for r in rows[1:]]
    assert [c[0] for c in cells] == ["Ours (Full), Arm", "Ours (Full), GS⁺"]
    assert cells[0][5:] == [""] * 6 and cells[1][5] == "65"  # the paper's numbers beside the GS⁺ row
    assert md.count("no recorded episode") == 1  # object reaching has none
    example = tmp_path / "report_figures" / "example_pose-reaching.png"
    assert example.read_bytes() == strip.read_bytes() and "report_figures/example_pose-reaching.png" in md


def test_paired_difference_matches_trials_and_bounds_the_effect():
    from exdof.eval.report import paired_difference

    n = 200
    rng = np.random.default_rng(0)
    base = rng.random(n) < 0.3
    better = base | (rng.random(n) < 0.2)  # b succeeds wherever a did, and on ~20% more
    cols = {
        "protocol": np.array(["pose-reaching"] * (2 * n + 1)),
        "method": np.array(["envnet"] * (2 * n + 1)),
        "data": np.array(["a"] * n + ["b"] * n + ["b"]),
        "world": np.array(["arm/0"] * (2 * n) + ["arm/1"]),
        "family": np.array(["sim"] * (2 * n + 1)),
        "trial": np.concatenate([np.arange(n), np.arange(n), [0]]),
        "success": np.concatenate([base, better, [True]]),  # the last row has no pair: left out
    }
    r = paired_difference(cols, ("envnet", "a"), ("envnet", "b"))
    assert r["n"] == n and r["diff"] == pytest.approx(better.mean() - base.mean())
    assert 0 < r["lo"] < r["diff"] < r["hi"]
    # Paired, the interval is narrower than the two rates' own intervals would allow.
    from exdof.eval.report import bootstrap_ci

    lo_a, hi_a = bootstrap_ci(base)
    assert r["hi"] - r["lo"] < hi_a - lo_a
    same = paired_difference(cols, ("envnet", "a"), ("envnet", "a"))
    assert same["diff"] == 0 and same["lo"] == 0 and same["hi"] == 0
    assert paired_difference(cols, ("envnet", "a"), ("envnet", "b"), family="heldout")["n"] == 0
    with pytest.raises(Exception, match="no column"):
        paired_difference(cols, ("envnet", "a"), ("envnet", "b"), metric="stuck")


def _ablation_rows(argv: list[str], capsys) -> dict[str, dict[str, list[str]]]:
    """``scripts/ablation_report.py``'s table rows, ``{family: {label: cells}}``."""
    import importlib.util

    script = Path(__file__).resolve().parents[2] / "scripts" / "ablation_report.py"
    spec = importlib.util.spec_from_file_location("ablation_report", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(argv)
    out: dict[str, dict[str, list[str]]] = {}
    family = None
    for line in capsys.readouterr().out.splitlines():
        if line in ("sim", "heldout"):
            family = out.setdefault(line, {})
        elif line.startswith("| envnet:"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            family[cells[0]] = cells[1:]
    return out


def test_ablation_report_pairs_each_lever_and_says_what_was_not_run(tmp_path, capsys):
    """The ablation table's SR and paired effects are :func:`paired_difference`'s on the same
    trials, against the entry before (or with ``--vs-first`` the first); its failure shares are
    the rows' attempts; an entry without trials in a family is "not run", with no effect."""
    from exdof.eval.report import paired_difference

    n, rng = 40, np.random.default_rng(1)
    why = {
        "attempts_unreachable": [2.0] * n,
        "attempts_collision": [1.0] * n,
        "attempts_limits": [0.0] * n,
        "attempts_other": [0.0] * n,
        "chosen": [[1.0, 2.0]] * n,
        "stuck_reason": [""] * n,
    }
    success = {d: rng.random(n) < p for d, p in (("a", 0.3), ("b", 0.7), ("c", 0.5))}
    groups = [_group("pose-reaching", "envnet", d, "sim", [0.1] * n, success=s) | why for d, s in success.items()]
    groups.append(_group("pose-reaching", "envnet", "a", "heldout", [0.1] * n, success=success["a"]) | why)
    run = _write(tmp_path / "ev", *groups)
    cols = load_trials(run)

    def effect(a: str, b: str) -> str:
        d = paired_difference(cols, ("envnet", a), ("envnet", b), family="sim")
        return f"{100 * d['diff']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]"

    chain = ["--chain", "envnet:a", "envnet:b", "envnet:c"]
    rows = _ablation_rows([str(run), *chain], capsys)
    sim = rows["sim"]
    assert [sim[f"envnet:{d}"][0] for d in "abc"] == [str(n)] * 3
    assert sim["envnet:b"][1].startswith(f"{100 * success['b'].mean():.1f} [")
    assert (sim["envnet:b"][2], sim["envnet:c"][2]) == (effect("a", "b"), effect("b", "c"))
    assert sim["envnet:a"][5:] == ["67 / 33 / 0", "50"]  # 2 unreachable, 1 collision; a(2) half the steps
    assert rows["heldout"]["envnet:a"][2] == "-" and rows["heldout"]["envnet:b"] == ["0", "not run", "", "", "", "", ""]
    first = _ablation_rows([str(run), *chain, "--vs-first"], capsys)["sim"]
    assert (first["envnet:b"][2], first["envnet:c"][2]) == (effect("a", "b"), effect("a", "c"))
