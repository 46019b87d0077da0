"""Plain-text tables for the operator: models and tracking beside the paper's figures.

The design's tables are in :mod:`armreg_embedded.design_report`, which needs python-control:
what identifies, teaches, plays back or reads a log loads this module without it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from armreg_embedded.fit import FitResult
from dbc.typechecking import NodeId

#: The paper's identified models, eq. 8: K [deg/s² per V], a [1/s].
PAPER_EQ8_MODELS: dict[NodeId, tuple[float, float]] = {1: (189.0, 24.0), 2: (569.0, 36.0),
                                                       3: (74.0, 14.0)}
#: The paper's playback RMS error, Table 2, deg.
PAPER_TABLE2_RMS: dict[NodeId, float] = {1: 0.81, 2: 0.92, 3: 0.34}
#: The paper's encoder resolution, Table 1: 500 lines x 4 (quadrature) x reduction, per turn.
PAPER_COUNTS_PER_REV: dict[NodeId, int] = {1: 500 * 4 * 51, 2: 500 * 4 * 51, 3: 500 * 4 * 33}


def table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """Format a table with right-aligned columns (floats to 4 significant digits)."""
    def cell(value: object) -> str:
        if isinstance(value, float):
            return f"{value:.4g}"
        return "–" if value is None else str(value)

    cells = [[cell(v) for v in row] for row in rows]
    widths = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    return "\n".join(lines)


def models_table(records: Mapping[NodeId, Mapping[str, Any]]) -> str:
    """Tabulate identified models: least squares (± 1 sigma), formula estimate, paper eq. 8.

    Parameters
    ----------
    records : mapping
        Per joint a record as ``session.fit_record`` makes it (and ``/identify/fit`` logs
        it): ``model`` (K, a, coulomb and their std), ``worst_nrmse_pct`` and ``formula``;
        the last two may be missing (a model from a profile).
    """
    rows: list[list[object]] = []
    for node, record in sorted(records.items()):
        model = record["model"]
        formula = record.get("formula") or {}
        paper = PAPER_EQ8_MODELS.get(node)
        rows.append([
            node, f"{model['K']:.1f} ± {model.get('K_std', 0.0):.2g}",
            f"{model['a']:.2f} ± {model.get('a_std', 0.0):.2g}",
            f"{model.get('coulomb', 0.0):.3f}", record.get("worst_nrmse_pct"),
            formula.get("K"), formula.get("a"),
            None if paper is None else f"{paper[0]:g}/(s(s+{paper[1]:g}))"])
    return table(["joint", "K deg/s²/V", "a 1/s", "coulomb V", "worst NRMSE %",
                  "K (formula)", "a (formula)", "paper eq. 8"], rows)


def formula_notes(fits: Mapping[NodeId, FitResult]) -> str:
    """Say what the paper's formula method saw on each representative step."""
    return "\n".join(f"  joint {n}: {fit.formula.method}: {fit.formula.note}"
                     for n, fit in sorted(fits.items()) if fit.formula is not None)


def playback_label(record: Mapping[str, Any]) -> str:
    """Name a playback record by its route, override and feed-forward."""
    return (f"{record['route']} at {record['override']:.0%}, "
            f"{'with' if record['feedforward'] else 'no'} feed-forward")


def tracking_table(records: Sequence[Mapping[str, Any]]) -> str:
    """Tabulate playback records as the paper's Table 2, with the paper's RMS beside ours.

    The records are ``PlaybackResult.record()`` or ``/playback/report`` messages: the CLI and
    the log report print the same table.
    """
    rows: list[list[object]] = []
    for record in records:
        for j in record["joints"]:
            rows.append([playback_label(record), j["node_id"], j["rms_deg"], j["max_err_deg"],
                         j["rms_taught_deg"], j["max_taught_deg"],
                         PAPER_TABLE2_RMS.get(j["node_id"])])
    return table(["playback", "joint", "RMS deg", "max deg", "RMS vs taught deg",
                  "max vs taught deg", "paper Table 2 RMS deg"], rows)
