"""The evaluation report: the paper's Tables I and II beside this run's numbers, stricter rates,
bootstrap intervals and figures, as one Markdown file (``exdof eval report DIR -o report.md``).

The runner writes one row per trial to ``DIR/trials.parquet``; :func:`write_report` reads it
(pyarrow and numpy only) and writes the Markdown plus PNG figures (matplotlib, Agg backend) into
``<out stem>_figures/`` beside it, referenced by relative path.

Units: positions in metres and angles in radians in the data and in :func:`summarize`; the
tables show position errors in cm (as the paper does), angles in rad, rates in %.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from exdof.errors import ConfigError, MissingFileError, UnknownKeyError
from exdof.eval.metrics import SUCCESS_E_P

__all__ = [
    "PAPER_TABLE_I",
    "PAPER_TABLE_II",
    "PaperScores",
    "SUCCESS_E_P",
    "TRIALS_FILE",
    "bootstrap_ci",
    "failure_summary",
    "paired_difference",
    "load_trials",
    "load_trials_of",
    "summarize",
    "write_report",
]

#: The runner's output file inside a run directory.
TRIALS_FILE = "trials.parquet"

POSE = "pose-reaching"
OBJECT = "object-reaching"
#: The bootstrap intervals of success rates: their level and resamples.
LEVEL, RESAMPLES = 0.95, 2000


class PaperScores(NamedTuple):
    """One cell group of the paper's tables, in the paper's units.

    ``sr``: success rate (%); ``e_p_mean``/``e_p_std``: position error mean and standard
    deviation (cm); ``e_r_mean``/``e_r_std``: rotation error (rad); ``e_p_digits``: the decimals
    the paper prints the position error with (1, or 0 for some Real entries of Table I).
    """

    sr: int
    e_p_mean: float
    e_p_std: float
    e_r_mean: float
    e_r_std: float
    e_p_digits: int = 1


#: Table I of the paper (random pose reaching), keyed by (method, data) in this library's names:
#: RO = ``ro``, IL = ``il``, MPC = ``envnet``; GS⁻ = ``gs-``, Arm = ``arm``, GS⁺ = ``gs+``.
#: Each value maps ``"sim"`` and ``"real"`` to the paper's scores.
PAPER_TABLE_I: dict[tuple[str, str], dict[str, PaperScores]] = {
    ("ro", "gs-"): {"sim": PaperScores(44, 7.1, 5.4, 0.32, 0.24), "real": PaperScores(19, 16, 11, 0.53, 0.41, 0)},
    ("ro", "arm"): {"sim": PaperScores(68, 4.9, 6.6, 0.18, 0.27), "real": PaperScores(47, 11, 12, 0.41, 0.44, 0)},
    ("ro", "gs+"): {"sim": PaperScores(56, 5.9, 6.3, 0.22, 0.27), "real": PaperScores(31, 15, 12, 0.44, 0.45, 0)},
    ("il", "gs-"): {"sim": PaperScores(46, 6.9, 5.5, 0.32, 0.23), "real": PaperScores(19, 15, 11, 0.52, 0.39, 0)},
    ("il", "arm"): {"sim": PaperScores(81, 3.4, 4.4, 0.09, 0.18), "real": PaperScores(19, 16, 12, 0.54, 0.41, 0)},
    ("il", "gs+"): {"sim": PaperScores(43, 6.9, 5.0, 0.22, 0.25), "real": PaperScores(48, 10, 11, 0.35, 0.37, 0)},
    ("envnet", "gs-"): {"sim": PaperScores(47, 7.1, 6.0, 0.31, 0.24), "real": PaperScores(20, 14, 10, 0.53, 0.41, 0)},
    ("envnet", "arm"): {"sim": PaperScores(85, 4.0, 3.5, 0.07, 0.17), "real": PaperScores(17, 15, 11, 0.46, 0.39, 0)},
    ("envnet", "gs+"): {"sim": PaperScores(89, 3.1, 2.6, 0.06, 0.13), "real": PaperScores(90, 3.5, 6.1, 0.11, 0.23)},
}

#: Table II of the paper (object reaching), keyed by method: Ours (EnvNet) = ``envnet``,
#: Ours (Full) = ``full`` (both trained on GS⁺). Each value maps ``"sim"`` and ``"real"``.
PAPER_TABLE_II: dict[str, dict[str, PaperScores]] = {
    "envnet": {"sim": PaperScores(36, 7.6, 5.0, 0.11, 0.11), "real": PaperScores(54, 5.6, 4.4, 0.11, 0.17)},
    "full": {"sim": PaperScores(65, 5.9, 6.4, 0.15, 0.12), "real": PaperScores(90, 3.6, 5.0, 0.14, 0.27)},
}

_TABLE_I_GROUPS = (("ro", "RO"), ("il", "IL"), ("envnet", "MPC"))
_TABLE_II_LABELS = {"envnet": "Ours (EnvNet)", "full": "Ours (Full)"}
_BOUNDS = ("oracle", "still")
_METHOD_ORDER = ("ro", "il", "envnet", "full", "oracle", "still")
_DATA_ORDER = ("gs-", "arm", "gs+", "")
_DATA_LABELS = {"gs-": "GS⁻", "arm": "Arm", "gs+": "GS⁺", "": "—"}
_FAMILY_ORDER = ("sim", "heldout")
_FAMILY_LABELS = {"sim": "Sim", "heldout": "Held-out"}
_MAIN_METHOD = {POSE: "envnet", OBJECT: "full"}


# --------------------------------------------------------------------------------------------
# Loading and statistics
# --------------------------------------------------------------------------------------------


def _trials_path(path: str | Path) -> Path:
    p = Path(path)
    return p / TRIALS_FILE if p.is_dir() or p.suffix != ".parquet" else p


def _column_to_numpy(col: pa.ChunkedArray) -> np.ndarray:
    t = col.type
    n = len(col)
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        rows = col.to_pylist()
        width = max((len(r) for r in rows if r is not None), default=0)
        out = np.full((n, width), np.nan)
        for i, r in enumerate(rows):
            if r:
                out[i, : len(r)] = [np.nan if v is None else v for v in r]
        return out
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return np.array(["" if v is None else v for v in col.to_pylist()], dtype=str)
    if pa.types.is_boolean(t):
        return np.asarray(pc.fill_null(col, False).to_numpy(), dtype=bool)
    if pa.types.is_floating(t):
        return np.asarray(pc.fill_null(col, math.nan).to_numpy(), dtype=np.float64)
    if pa.types.is_integer(t):
        if col.null_count:
            return np.array([np.nan if v is None else v for v in col.to_pylist()], dtype=np.float64)
        return np.asarray(col.to_numpy(), dtype=np.int64)
    return np.asarray(col.to_numpy())


def load_trials(path: str | Path) -> dict[str, np.ndarray]:
    """The runner's trials as numpy columns, one entry per row.

    ``path`` is a run directory (holding ``trials.parquet``) or the Parquet file itself. Strings
    become ``str`` arrays (nulls as ``""``), booleans ``bool`` (nulls False), floats ``float64``
    (nulls NaN), integers ``int64``, and list columns (joints, 4x4 poses row-major) 2-D ``float64``
    arrays ``(n, width)``. Units as written by the runner (m, rad, s).

    Raises:
        MissingFileError: (a ``FileNotFoundError``) no ``trials.parquet`` there (the evaluation has
            not been run into it).
    """
    file = _trials_path(path)
    if not file.is_file():
        raise MissingFileError(
            f"no trials at {file}: run the evaluation into that folder first "
            f"(`exdof eval pose-reaching|object-reaching ... --out {file.parent}` writes {TRIALS_FILE}), "
            "then make the report"
        )
    table = pq.read_table(file)
    return {name: _column_to_numpy(table.column(name)) for name in table.column_names}


def load_trials_of(paths: Sequence[str | Path]) -> dict[str, np.ndarray]:
    """:func:`load_trials` of several run directories, concatenated: the columns all of them
    have, list columns NaN-padded to the widest."""
    parts = [load_trials(p) for p in paths]
    out = {}
    for k in (k for k in parts[0] if all(k in p for p in parts)):
        arrays = [p[k] for p in parts]
        if arrays[0].ndim == 2:
            width = max(a.shape[1] for a in arrays)
            arrays = [np.pad(a, ((0, 0), (0, width - a.shape[1])), constant_values=np.nan) for a in arrays]
        out[k] = np.concatenate(arrays)
    return out


def bootstrap_ci(
    success: np.ndarray, level: float = LEVEL, resamples: int = RESAMPLES, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap interval of a success rate (fractions 0..1).

    Resampling ``n`` trials with replacement from ``k`` successes gives a Binomial(n, k/n) count,
    so the resamples are drawn that way (same distribution as index resampling, O(resamples)
    memory). Deterministic for a ``seed``; ``(nan, nan)`` for no trials; ``(1, 1)`` when all
    succeeded and ``(0, 0)`` when none did.
    """
    if not 0.0 < level < 1.0:
        raise ConfigError(f"level must be in (0, 1), got {level}")
    if resamples < 1:
        raise ConfigError(f"resamples must be >= 1, got {resamples}")
    s = np.asarray(success, dtype=bool).ravel()
    n = s.size
    if n == 0:
        return (math.nan, math.nan)
    p = float(s.mean())
    rates = np.random.default_rng(seed).binomial(n, p, size=resamples) / n
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(rates, [alpha, 1.0 - alpha])
    return (float(lo), float(hi))


def paired_difference(
    cols: Mapping[str, np.ndarray],
    a: tuple[str, str],
    b: tuple[str, str],
    metric: str = "success",
    family: str | None = None,
    protocol: str | None = None,
    level: float = LEVEL,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> dict:
    """The paired effect of method ``b`` over method ``a`` (each ``(method, data)``) on the
    trials both ran (matched by protocol, world and trial index: the same start and goal):
    the rates of ``metric`` (a bool column: ``success``, ``stuck``) of each and ``b - a``, with
    a percentile-bootstrap interval at ``level`` over the matched trials (resampled together,
    so the pairing's correlation is kept).

    Returns ``{"n", "a", "b", "diff", "lo", "hi"}`` (fractions); NaN without matched trials."""
    if metric not in cols:
        raise UnknownKeyError(f"no column {metric!r} in the trials: {sorted(cols)}")

    def rows(m: tuple[str, str]) -> dict[tuple, bool]:
        sel = (cols["method"] == m[0]) & (cols["data"] == m[1])
        if family is not None:
            sel &= cols["family"] == family
        if protocol is not None:
            sel &= cols["protocol"] == protocol
        out = {}
        for i in np.flatnonzero(sel):
            out.setdefault((cols["protocol"][i], cols["world"][i], int(cols["trial"][i])), bool(cols[metric][i]))
        return out

    ra, rb = rows(a), rows(b)
    keys = sorted(set(ra) & set(rb))
    if not keys:
        return {"n": 0, "a": math.nan, "b": math.nan, "diff": math.nan, "lo": math.nan, "hi": math.nan}
    va = np.array([ra[k] for k in keys], dtype=np.float64)
    vb = np.array([rb[k] for k in keys], dtype=np.float64)
    d = vb - va
    idx = np.random.default_rng(seed).integers(0, len(d), size=(resamples, len(d)))
    means = d[idx].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return {"n": len(keys), "a": float(va.mean()), "b": float(vb.mean()), "diff": float(d.mean()), "lo": float(lo),
            "hi": float(hi)}  # fmt: skip


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else math.nan


def _std(x: np.ndarray) -> float:
    return float(np.std(x)) if len(x) else math.nan


def _sort_key(key: tuple) -> tuple:
    return tuple((0, v, "") if isinstance(v, int | float) else (1, 0, str(v)) for v in key)


def _python(v):
    return v.item() if isinstance(v, np.generic) else v


def summarize(
    cols: Mapping[str, np.ndarray],
    by: Sequence[str] = ("protocol", "method", "data", "family"),
    *,
    level: float = LEVEL,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> list[dict]:
    """Per-group scores, one dict per distinct value of the ``by`` columns (sorted by them).

    Each dict holds the group keys and: ``n``; ``sr`` (fraction of ``success``) with ``sr_lo``,
    ``sr_hi`` (percentile bootstrap at ``level``); ``e_p_mean``, ``e_p_std`` (m, ddof 0);
    ``e_r_mean``, ``e_r_std`` (rad); ``sr_1cm``, ``sr_2cm`` (fraction with e_p < 0.01 / 0.02 m);
    ``sr_5cm_0p1rad`` (e_p < 0.05 m and e_r < 0.1 rad); ``stuck_rate``; ``steps_mean``;
    ``time_mean`` (wall s per trial). Errors are the runner's min-composed ``e_p``/``e_r``; a NaN
    error (a failed trial) makes its group's mean NaN rather than being dropped silently.
    """
    missing = [b for b in by if b not in cols]
    if missing:
        raise UnknownKeyError(f"cannot group by {missing}: the trials have columns {sorted(cols)}")
    n_rows = len(cols["success"])
    keys = list(zip(*(cols[b].tolist() for b in by), strict=True)) if by else [()] * n_rows
    groups: dict[tuple, list[int]] = {}
    for i, k in enumerate(keys):
        groups.setdefault(k, []).append(i)
    e_p_all = np.asarray(cols["e_p"], dtype=np.float64)
    e_r_all = np.asarray(cols["e_r"], dtype=np.float64)
    out = []
    for key in sorted(groups, key=_sort_key):
        idx = np.asarray(groups[key])
        success = np.asarray(cols["success"], dtype=bool)[idx]
        e_p, e_r = e_p_all[idx], e_r_all[idx]
        lo, hi = bootstrap_ci(success, level=level, resamples=resamples, seed=seed)
        row = {b: _python(v) for b, v in zip(by, key, strict=True)}
        row.update(
            n=len(idx),
            sr=_mean(success),
            sr_lo=lo,
            sr_hi=hi,
            e_p_mean=_mean(e_p),
            e_p_std=_std(e_p),
            e_r_mean=_mean(e_r),
            e_r_std=_std(e_r),
            sr_1cm=_mean(e_p < 0.01),
            sr_2cm=_mean(e_p < 0.02),
            sr_5cm_0p1rad=_mean((e_p < SUCCESS_E_P) & (e_r < 0.1)),
            stuck_rate=_mean(np.asarray(cols["stuck"], dtype=bool)[idx]) if "stuck" in cols else math.nan,
            steps_mean=_mean(np.asarray(cols["steps"], dtype=np.float64)[idx]) if "steps" in cols else math.nan,
            time_mean=_mean(np.asarray(cols["time"], dtype=np.float64)[idx]) if "time" in cols else math.nan,
        )
        out.append(row)
    return out


# --------------------------------------------------------------------------------------------
# Formatting
# --------------------------------------------------------------------------------------------


def _rank(value: str, order: Sequence[str]) -> tuple[int, str]:
    return (order.index(value), "") if value in order else (len(order), value)


def _data_label(data: str) -> str:
    return _DATA_LABELS.get(data, data)


def _family_label(family: str) -> str:
    return _FAMILY_LABELS.get(family, family)


def _md(text: str) -> str:
    return str(text).replace("|", "\\|")


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(_md(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_md(c) for c in r) + " |" for r in rows]
    return lines


def _num(x: float, digits: int) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.{digits}f}"


def _mean_std(mean: float, std: float, digits: int, scale: float = 1.0) -> str:
    return f"{_num(mean * scale, digits)} ({_num(std * scale, digits)})"


def _pct(x: float, digits: int = 0) -> str:
    return _num(100.0 * x, digits)


def _our_cells(s: dict | None) -> list[str]:
    """SR % [CI], e_p mean (std) cm, e_r mean (std) rad, n; blanks for an absent group."""
    if s is None:
        return ["", "", "", ""]
    return [
        f"{_pct(s['sr'])} [{_pct(s['sr_lo'])}, {_pct(s['sr_hi'])}]",
        _mean_std(s["e_p_mean"], s["e_p_std"], 1, scale=100.0),
        _mean_std(s["e_r_mean"], s["e_r_std"], 2),
        str(s["n"]),
    ]


def _paper_cells(scores: dict[str, PaperScores] | None) -> list[str]:
    out = []
    for env in ("sim", "real"):
        p = None if scores is None else scores.get(env)
        if p is None:
            out += ["", "", ""]
        else:
            out += [
                str(p.sr),
                _mean_std(p.e_p_mean, p.e_p_std, p.e_p_digits),
                _mean_std(p.e_r_mean, p.e_r_std, 2),
            ]
    return out


def _headers(families: Sequence[str]) -> list[str]:
    h = []
    for f in families:
        lab = _family_label(f)
        h += [f"{lab} SR % [95% CI]", f"{lab} e_p cm", f"{lab} e_r rad", f"{lab} n"]
    paper = [f"Paper {env} {col}" for env in ("Sim", "Real") for col in ("SR %", "e_p cm", "e_r rad")]
    return [*h, *paper]


def _families(cols: Mapping[str, np.ndarray], mask: np.ndarray) -> list[str]:
    return sorted(set(cols["family"][mask].tolist()), key=lambda f: _rank(f, _FAMILY_ORDER))


def _method_data(cols: Mapping[str, np.ndarray], mask: np.ndarray) -> list[tuple[str, str]]:
    pairs = set(zip(cols["method"][mask].tolist(), cols["data"][mask].tolist(), strict=True))
    return sorted(pairs, key=lambda md: (_rank(md[0], _METHOD_ORDER), _rank(md[1], _DATA_ORDER)))


def _row(
    lead: list[str],
    stats: dict[tuple, dict],
    key: tuple[str, str, str],
    families: Sequence[str],
    paper: dict[str, PaperScores] | None,
) -> list[str]:
    """One row of Table I or II: the ``lead`` cells, ours per family (the statistics of
    ``(*key, family)``, ``key`` = protocol, method, data), then the paper's."""
    ours = [c for f in families for c in _our_cells(stats.get((*key, f)))]
    return lead + ours + _paper_cells(paper)


def _table_i(cols: Mapping[str, np.ndarray], stats: dict[tuple, dict]) -> list[str]:
    mask = cols["protocol"] == POSE
    families = _families(cols, mask)
    pairs = _method_data(cols, mask)
    rows = []
    used = set()
    for method, label in _TABLE_I_GROUPS:
        mine = [md for md in pairs if md[0] == method]
        for j, (m, d) in enumerate(mine):
            lead = [label if j == 0 else "", _data_label(d)]
            rows.append(_row(lead, stats, (POSE, m, d), families, PAPER_TABLE_I.get((m, d))))
            used.add((m, d))
    rest = [md for md in pairs if md not in used]
    rest.sort(key=lambda md: (0 if md[0] in _BOUNDS else 1, _rank(md[0], _METHOD_ORDER), _rank(md[1], _DATA_ORDER)))
    for m, d in rest:
        rows.append(_row([m, _data_label(d)], stats, (POSE, m, d), families, None))
    return [
        "## Table I: random pose reaching",
        "",
        "Rows as in the paper's Table I: RO (`ro`), IL (`il`) and MPC (`envnet`, the paper's method with GS⁺), "
        "each trained on GS⁻ / Arm / GS⁺; then the bounds `oracle` and `still`, then any other method. "
        "Our columns: SR % with its bootstrap 95% interval, e_p mean (std) in cm, e_r mean (std) in rad, "
        "trials n. The paper's Real column has no counterpart in simulation; the held-out worlds are unseen "
        "environments, the nearest analogue.",
        "",
        *_table(["Training", "Data", *_headers(families)], rows),
        "",
    ]


def _table_ii(cols: Mapping[str, np.ndarray], stats: dict[tuple, dict]) -> list[str]:
    mask = cols["protocol"] == OBJECT
    families = _families(cols, mask)
    pairs = _method_data(cols, mask)
    order = ("envnet", "full", *_BOUNDS)
    pairs.sort(key=lambda md: (_rank(md[0], order), _rank(md[1], _DATA_ORDER)))
    per_method: dict[str, list[str]] = {}
    for m, d in pairs:
        per_method.setdefault(m, []).append(d)
    rows = []
    for m, d in pairs:
        datas = per_method[m]
        label = _TABLE_II_LABELS.get(m, m)
        if len(datas) > 1:
            label = f"{label}, {_data_label(d)}"
        # The paper's "Ours" rows are trained on GS⁺: its numbers go beside the gs+ row, or beside
        # the method's only row.
        paper = PAPER_TABLE_II.get(m) if (d == "gs+" or len(datas) == 1) else None
        rows.append(_row([label], stats, (OBJECT, m, d), families, paper))
    return [
        "## Table II: object reaching",
        "",
        "Rows as in the paper's Table II: Ours (EnvNet) = `envnet` (EnvNet only), Ours (Full) = `full` "
        "(EnvNet and ObjNet with the selector); then the bounds `oracle` and `still`, then any other method. "
        "Columns as in Table I.",
        "",
        *_table(["Method", *_headers(families)], rows),
        "",
    ]


def _strict_tables(cols: Mapping[str, np.ndarray], summary: list[dict], protocols: Sequence[str]) -> list[str]:
    lines = [
        "## Stricter rates",
        "",
        "Fractions of trials (%) with the min-composed e_p below 1, 2 and 5 cm (5 cm is the paper's success), "
        "and below 5 cm with e_r below 0.1 rad; stuck %: trials ended by the stuck detector; steps and wall "
        "seconds: means per trial.",
        "",
    ]
    header = ["Method", "Data", "Family", "n", "SR@1cm", "SR@2cm", "SR@5cm", "SR@5cm&e_r<0.1rad", "stuck %"]
    header += ["mean steps", "mean wall s"]
    for proto in protocols:
        rows = [s for s in summary if s["protocol"] == proto]
        rows.sort(
            key=lambda s: (
                _rank(s["method"], _METHOD_ORDER),
                _rank(s["data"], _DATA_ORDER),
                _rank(s["family"], _FAMILY_ORDER),
            )
        )
        body = [
            [
                s["method"],
                _data_label(s["data"]),
                _family_label(s["family"]),
                str(s["n"]),
                _pct(s["sr_1cm"], 1),
                _pct(s["sr_2cm"], 1),
                _pct(s["sr"], 1),
                _pct(s["sr_5cm_0p1rad"], 1),
                _pct(s["stuck_rate"], 1),
                _num(s["steps_mean"], 1),
                _num(s["time_mean"], 2),
            ]
            for s in rows
        ]
        lines += [f"### {proto}", "", *_table(header, body), ""]
    return lines


def failure_summary(cols: Mapping[str, np.ndarray], idx: np.ndarray) -> dict:
    """Why the trials ``idx`` ended where they did, from their rows' planning columns
    (:func:`exdof.eval.runner.why_columns`): ``stuck`` (fraction of trials), ``failed_per_trial``
    (failed planning attempts per trial), the shares of those attempts by reason
    (``unreachable``, ``collision``, ``limits``, ``other``), the shares of executed control steps
    that ran step 1 of the sequence (``step_1``) or a later one (``step_later``), and
    ``stuck_all_unreachable`` (the fraction of stuck trials whose last step failed only for
    reach). NaN where there is nothing to count."""
    stuck = np.asarray(cols["stuck"], dtype=bool)[idx]
    kinds = ("unreachable", "collision", "limits", "other")
    reasons = {k: np.asarray(cols[f"attempts_{k}"], dtype=np.float64)[idx] for k in kinds}
    failed = sum(r.sum() for r in reasons.values())
    chosen = np.asarray(cols["chosen"], dtype=np.float64)[idx]
    executed = chosen[np.isfinite(chosen) & (chosen > 0)]
    why = np.asarray(cols["stuck_reason"])[idx][stuck]
    only_reach = [bool(w) and all(part.startswith("unreachable") for part in w.split(", ")) for w in why]
    return {
        "n": len(idx),
        "stuck": _mean(stuck),
        "failed_per_trial": float(failed / len(idx)) if len(idx) else math.nan,
        **{k: float(v.sum() / failed) if failed else math.nan for k, v in reasons.items()},
        "step_1": _mean(executed == 1),
        "step_later": _mean(executed > 1),
        "stuck_all_unreachable": _mean(np.asarray(only_reach, dtype=bool)),
    }


def _failure_tables(cols: Mapping[str, np.ndarray], protocols: Sequence[str]) -> list[str]:
    """The planning outcomes by method (rows written before these columns existed are left out)."""
    if "chosen" not in cols:
        return []
    has = np.asarray([bool(s) for s in cols["step_attempts"]]) | np.isfinite(cols["chosen"]).any(axis=1)
    lines = [
        "## Why trials stopped",
        "",
        "From each trial's row (`chosen`, `attempts_*`, `stuck_reason`): stuck %, failed planning attempts per "
        "trial and their reasons (% of the failed attempts), the executed control steps that ran step 1 of the "
        "proposed sequence or a later one (the receding horizon's fallback), and the stuck trials whose last "
        "step failed only because no step was reachable.",
        "",
    ]
    header = ["Method", "Data", "Family", "n", "stuck %", "failed / trial", "unreachable %", "collision %"]
    header += ["limits %", "other %", "ran a(1) %", "ran a(2..N) %", "stuck: all unreachable %"]
    for proto in protocols:
        mask = (cols["protocol"] == proto) & has
        groups: dict[tuple, list[int]] = {}
        for i in np.flatnonzero(mask):
            groups.setdefault((cols["method"][i], cols["data"][i], cols["family"][i]), []).append(int(i))
        if not groups:
            continue
        order = sorted(
            groups,
            key=lambda g: (_rank(g[0], _METHOD_ORDER), _rank(g[1], _DATA_ORDER), _rank(g[2], _FAMILY_ORDER)),
        )
        body = []
        for g in order:
            f = failure_summary(cols, np.asarray(groups[g]))
            body.append(
                [g[0], _data_label(g[1]), _family_label(g[2]), str(f["n"]), _pct(f["stuck"], 1)]
                + [_num(f["failed_per_trial"], 1)]
                + [_pct(f[k], 0) for k in ("unreachable", "collision", "limits", "other", "step_1", "step_later")]
                + [_pct(f["stuck_all_unreachable"], 0)]
            )
        lines += [f"### {proto}", "", *_table(header, body), ""]
    return lines


def _header(cols: Mapping[str, np.ndarray], run_dir: Path, protocols: Sequence[str]) -> list[str]:
    n = len(cols["protocol"])
    lines = ["# Evaluation report", "", f"Run: `{run_dir}`; {n} trials.", ""]
    for proto in protocols:
        mask = cols["protocol"] == proto
        worlds = sorted(set(cols["world"][mask].tolist()))
        fam_counts = {f: int(np.sum(mask & (cols["family"] == f))) for f in _families(cols, mask)}
        fams = ", ".join(f"{_family_label(f)} {c}" for f, c in fam_counts.items())
        shown = ", ".join(worlds[:12]) + (f", … ({len(worlds) - 12} more)" if len(worlds) > 12 else "")
        plural = "world" if len(worlds) == 1 else "worlds"
        methods = []
        for m, d in _method_data(cols, mask):
            c = int(np.sum(mask & (cols["method"] == m) & (cols["data"] == d)))
            methods.append(f"{m} ({_data_label(d)}): {c}" if d else f"{m}: {c}")
        lines += [
            f"- **{proto}**: {int(mask.sum())} trials ({fams}) in {len(worlds)} {plural} ({shown})",
            f"  - methods (data): {'; '.join(methods)}",
        ]
        if proto == OBJECT and "dx" in cols and "dy" in cols:
            dx, dy = cols["dx"][mask], cols["dy"][mask]
            ok = np.isfinite(dx) & np.isfinite(dy)
            objects = sorted({o for o in cols["object"][mask].tolist() if o}) if "object" in cols else []
            if objects:
                lines.append(f"  - objects: {', '.join(objects)}")
            if ok.any():
                lines.append(
                    f"  - object displacement: dx in [{dx[ok].min():.3f}, {dx[ok].max():.3f}] m, "
                    f"dy in [{dy[ok].min():.3f}, {dy[ok].max():.3f}] m"
                )
    lines += [
        "",
        "Errors are taken at the step where e_p + 0.1 e_r was smallest (the paper's rule); a trial succeeds "
        f"when that e_p is below 5 cm. Intervals: percentile bootstrap, {RESAMPLES} resamples, {LEVEL:.0%}.",
        "",
    ]
    return lines


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def _line_label(method: str, data: str) -> str:
    return f"{method} ({_data_label(data)})" if data else method


_LINESTYLES = {"gs-": ":", "arm": "--", "gs+": "-", "": "-"}


def _styles(pairs: Sequence[tuple[str, str]]) -> dict[tuple[str, str], dict]:
    """One colour per method, one line style per training data (GS⁻ dotted, Arm dashed, GS⁺ solid)."""
    methods = list(dict.fromkeys(m for m, _ in pairs))
    colours = plt.get_cmap("tab10").colors
    return {
        (m, d): {"color": colours[methods.index(m) % len(colours)], "linestyle": _LINESTYLES.get(d, "-.")}
        for m, d in pairs
    }


def _legend_right(ax) -> None:
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))


def _fig_distribution(cols: Mapping[str, np.ndarray], protocols: Sequence[str], path: Path) -> Path:
    fig, axes = plt.subplots(1, len(protocols), figsize=(5.0 * len(protocols), 4.0), squeeze=False)
    for ax, proto in zip(axes[0], protocols, strict=True):
        mask = cols["protocol"] == proto
        # A start/goal pair is run once per method: plot each (world, initial errors) once.
        seen: dict[tuple, int] = {}
        for i in np.flatnonzero(mask):
            seen.setdefault((cols["world"][i], float(cols["init_e_p"][i]), float(cols["init_e_r"][i])), int(i))
        idx = np.asarray(list(seen.values()), dtype=np.int64)
        for fam in _families(cols, mask):
            sel = idx[cols["family"][idx] == fam]
            ax.scatter(100.0 * cols["init_e_p"][sel], cols["init_e_r"][sel], s=10, alpha=0.6, label=_family_label(fam))
        ax.set_xlabel("initial e_p (cm)")
        ax.set_ylabel("initial e_r (rad)")
        ax.set_title(f"{proto}: {len(idx)} start/goal pairs")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, path)


def _bin_edges(values: np.ndarray, bins: int = 5) -> np.ndarray:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return np.array([0.0, 1.0])
    edges = np.unique(np.quantile(v, np.linspace(0.0, 1.0, bins + 1)))
    if edges.size < 2:
        half = max(abs(float(edges[0])) * 0.05, 1e-6)
        edges = np.array([edges[0] - half, edges[0] + half])
    return edges


def _binned_rate(x: np.ndarray, success: np.ndarray, edges: np.ndarray) -> np.ndarray:
    b = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
    out = np.full(len(edges) - 1, np.nan)
    for k in range(len(edges) - 1):
        sel = (b == k) & np.isfinite(x)
        if sel.any():
            out[k] = 100.0 * success[sel].mean()
    return out


def _fig_sr_vs_initial(cols: Mapping[str, np.ndarray], protocols: Sequence[str], path: Path) -> Path:
    fig, axes = plt.subplots(len(protocols), 2, figsize=(11.0, 3.8 * len(protocols)), squeeze=False)
    for row, proto in zip(axes, protocols, strict=True):
        mask = cols["protocol"] == proto
        for ax, name, scale, unit in ((row[0], "init_e_p", 100.0, "cm"), (row[1], "init_e_r", 1.0, "rad")):
            x_all = cols[name] * scale
            edges = _bin_edges(x_all[mask])
            centres = 0.5 * (edges[:-1] + edges[1:])
            pairs = _method_data(cols, mask)
            styles = _styles(pairs)
            for m, d in pairs:
                sel = mask & (cols["method"] == m) & (cols["data"] == d)
                rate = _binned_rate(x_all[sel], cols["success"][sel], edges)
                ax.plot(centres, rate, marker="o", markersize=4, label=_line_label(m, d), **styles[(m, d)])
            ax.set_xlabel(f"initial {'distance e_p' if unit == 'cm' else 'angle e_r'} ({unit}), equal-count bins")
            ax.set_ylabel("success rate (%)")
            ax.set_ylim(-3, 103)
            ax.set_title(proto)
            ax.grid(alpha=0.3)
        _legend_right(row[1])
    return _save(fig, path)


def _fig_final_hist(cols: Mapping[str, np.ndarray], protocols: Sequence[str], path: Path) -> Path:
    fig, axes = plt.subplots(1, len(protocols), figsize=(6.5 * len(protocols), 4.0), squeeze=False)
    for ax, proto in zip(axes[0], protocols, strict=True):
        mask = cols["protocol"] == proto
        e = 100.0 * cols["e_p"][mask]
        pos = e[np.isfinite(e) & (e > 0)]
        lo = max(float(pos.min()), 1e-3) if pos.size else 0.1
        hi = float(pos.max()) if pos.size else 10.0
        lo, hi = min(lo, SUCCESS_E_P * 100.0 / 2.0), max(hi, SUCCESS_E_P * 100.0 * 2.0)
        bins = np.geomspace(lo, hi * 1.0001, 30)
        pairs = _method_data(cols, mask)
        styles = _styles(pairs)
        for m, d in pairs:
            sel = mask & (cols["method"] == m) & (cols["data"] == d)
            v = 100.0 * cols["e_p"][sel]
            v = np.clip(v[np.isfinite(v)], lo, hi)
            ax.hist(v, bins=bins, histtype="step", linewidth=1.5, label=_line_label(m, d), **styles[(m, d)])
        ax.axvline(SUCCESS_E_P * 100.0, color="k", linestyle="--", linewidth=1, label="5 cm (success)")
        ax.set_xscale("log")
        ax.set_xlabel("final e_p at the min-composed step (cm)")
        ax.set_ylabel("trials")
        ax.set_title(proto)
        _legend_right(ax)
        ax.grid(alpha=0.3)
    return _save(fig, path)


def _example_row(cols: Mapping[str, np.ndarray], proto: str, run_dir: Path) -> int | None:
    """The first trial (in trial order) of ``proto`` with a recording holding ``strip.png``, of the
    protocol's main method if it has one, else of any method."""
    if "recording" not in cols:
        return None
    mask = (cols["protocol"] == proto) & (cols["recording"] != "")
    idx = np.flatnonzero(mask)
    idx = idx[np.argsort(cols["trial"][idx], kind="stable")]
    idx = [int(i) for i in idx if (run_dir / cols["recording"][i] / "strip.png").is_file()]
    main = _MAIN_METHOD.get(proto)
    preferred = [i for i in idx if cols["method"][i] == main]
    return (preferred or idx or [None])[0]


def _figures(
    cols: Mapping[str, np.ndarray], run_dir: Path, fig_dir: Path, rel: str, protocols: Sequence[str]
) -> list[str]:
    fig_dir.mkdir(parents=True, exist_ok=True)
    lines = ["## Figures", ""]

    def embed(file: Path, alt: str, caption: str) -> None:
        lines.extend([f"![{alt}]({rel}/{file.name})", "", f"*{caption}*", ""])

    embed(
        _fig_distribution(cols, protocols, fig_dir / "trial_distribution.png"),
        "trial distribution",
        "(a) The trials: initial position error (cm) against initial rotation error (rad), per protocol.",
    )
    embed(
        _fig_sr_vs_initial(cols, protocols, fig_dir / "sr_vs_initial.png"),
        "success rate against initial error",
        "(b) Success rate against the initial distance (left) and angle (right), 5 equal-count bins, "
        "one line per method (data).",
    )
    embed(
        _fig_final_hist(cols, protocols, fig_dir / "final_e_p_hist.png"),
        "final position error histograms",
        "(c) Histograms of the final e_p (min-composed step, cm, log bins) per method (data); dashed: 5 cm.",
    )
    for proto in protocols:
        i = _example_row(cols, proto, run_dir)
        if i is None:
            lines += [f"(d) {proto}: no recorded episode in this run.", ""]
            continue
        dst = fig_dir / f"example_{proto}.png"
        shutil.copyfile(run_dir / cols["recording"][i] / "strip.png", dst)
        m, d = str(cols["method"][i]), str(cols["data"][i])
        embed(
            dst,
            f"example episode, {proto}",
            f"(d) {proto}, an example episode: {_line_label(m, d)}, world {cols['world'][i]}, trial "
            f"{int(cols['trial'][i])}, e_p {100.0 * cols['e_p'][i]:.1f} cm, e_r {cols['e_r'][i]:.2f} rad "
            f"(recording `{cols['recording'][i]}`).",
        )
    return lines


# --------------------------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------------------------


def write_report(run_dir: str | Path, out: str | Path | None = None, preamble: Sequence[str] = ()) -> Path:
    """Write the Markdown report of a run and its figures; returns the Markdown's path.

    ``run_dir`` is the runner's output directory (or its ``trials.parquet``); recordings are
    resolved relative to it. ``out`` defaults to ``run_dir/report.md``; the PNG figures go to
    ``<out stem>_figures/`` beside it and are referenced by relative path. The report holds a
    header (trials, worlds, methods per protocol), Table I (pose reaching, if any) and Table II
    (object reaching, if any) beside the paper's numbers, the stricter rates per protocol, and
    the figures: trial distribution, success against initial distance/angle, final-error
    histograms and, per protocol, one example episode strip. ``preamble``: Markdown lines that
    replace the report's title (e.g. a reproduction's summary, ending in its own heading).
    """
    file = _trials_path(run_dir)
    run_dir = file.parent
    cols = load_trials(file)
    out = Path(out) if out is not None else run_dir / "report.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig_dir = out.parent / f"{out.stem}_figures"

    n = len(cols.get("protocol", ()))
    if n == 0:
        out.write_text(f"# Evaluation report\n\nRun: `{run_dir}`; no trials in {file.name}.\n")
        return out
    protocols = sorted(set(cols["protocol"].tolist()), key=lambda p: _rank(p, (POSE, OBJECT)))
    summary = summarize(cols)
    stats = {(s["protocol"], s["method"], s["data"], s["family"]): s for s in summary}

    lines = _header(cols, run_dir, protocols)
    if preamble:
        lines = [*preamble, *lines[1:]]  # the header's first line is the title
    if POSE in protocols:
        lines += _table_i(cols, stats)
    if OBJECT in protocols:
        lines += _table_ii(cols, stats)
    lines += _strict_tables(cols, summary, protocols)
    lines += _failure_tables(cols, protocols)
    lines += _figures(cols, run_dir, fig_dir, fig_dir.name, protocols)
    out.write_text("\n".join(lines).rstrip() + "\n")
    return out
