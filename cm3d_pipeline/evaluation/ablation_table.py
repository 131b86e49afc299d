"""The refinement ablation's table: each row's pseudo-label metrics read from its label store.

`cm3d ablation` (cm3d_pipeline.commands.ablation) labels each row of `ablation_configs()` into
`<out>/labels/<row>`; `collect_table` reads the rows' `pseudo_label_eval_all` and writes
`<out>/ablation.json` and `.md`, which the `ablation_table` asset shows.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

from cm3d_pipeline.atomic import atomic_write_json, atomic_write_text
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.labelstore import LabelStore

logger = logging.getLogger(__name__)

# METHOD.md section 5: the paper's ablation (nuScenes val, mAP %), for reference beside ours.
PAPER_MAP = {"baseline": 18.6, "+prompts": 19.7, "+accumulation": 20.0, "+erosion": 20.2,
             "+compensation": 21.8, "+nms": 22.8, "+late_fusion": 23.0}


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "row"


def row_label_root(out_dir: str | Path, row: str) -> Path:
    """The label store of one ablation row."""
    return Path(out_dir) / "labels" / _slug(row)


def collect_table(out_dir: str | Path, rows: list[str], *, seconds: dict[str, float] | None = None) -> list[dict[str, Any]]:
    """Read each row's pseudo-label metrics, write `<out>/ablation.json` and `.md`, return the table.

    Raises:
        Cm3dError: a row has no results (naming it and the command that makes them) or evaluated nothing.
    """
    out_dir = Path(out_dir)
    table: list[dict[str, Any]] = []
    for name in rows:
        root = row_label_root(out_dir, name)
        if LabelStore(root).find("pseudo_label_eval_all") is None:
            raise Cm3dError(f"ablation row {name!r} has no results in {root}; run `cm3d ablation --logs LOGS --out {out_dir}` first")
        summary = LabelStore(root).read("pseudo_label_eval_all")
        if not summary.get("evaluated"):
            raise Cm3dError(f"ablation row {name}: {summary.get('reason', 'nothing evaluated')}")
        row = {"row": name, "mAP": summary["mAP"], "NDS": summary["NDS"],
               **{k: summary[k] for k in ("mATE", "mASE", "mAOE", "mAVE", "mAAE")},
               "agnostic_mAP": (summary.get("class_agnostic") or {}).get("mAP"),
               "seconds": (seconds or {}).get(name), "paper_mAP": PAPER_MAP.get(name)}
        row["delta_mAP"] = row["mAP"] - table[-1]["mAP"] if table else 0.0
        table.append(row)
        logger.info("ablation %s: mAP %.4f NDS %.4f", name, row["mAP"], row["NDS"])
    _write(out_dir, table)
    return table


def markdown_table(table: list[dict[str, Any]]) -> str:
    """The ablation as a Markdown table (mAP and NDS in %, as the paper prints them)."""
    lines = ["| row | mAP | change | NDS | mATE | mASE | mAOE | mAVE | class-agnostic AP | paper mAP |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        paper = f"{r['paper_mAP']:.1f}" if r.get("paper_mAP") is not None else ""
        agnostic = f"{100 * r['agnostic_mAP']:.1f}" if r.get("agnostic_mAP") is not None else ""
        mave = f"{r['mAVE']:.3f}" if r.get("mAVE") is not None else ""
        lines.append(f"| {r['row']} | {100 * r['mAP']:.1f} | {100 * r['delta_mAP']:+.1f} | {100 * r['NDS']:.1f} | "
                     f"{r['mATE']:.3f} | {r['mASE']:.3f} | {r['mAOE']:.3f} | {mave} | {agnostic} | {paper} |")
    return "\n".join(lines) + "\n"


def _write(out_dir: Path, table: list[dict[str, Any]]) -> None:
    atomic_write_json(out_dir / "ablation.json", table)
    atomic_write_text(out_dir / "ablation.md", markdown_table(table))


