"""A run's metrics: ``metrics.jsonl`` (appended, flushed per row), ``metrics.csv`` and ``loss_curve.png``.

The JSONL file is the record; the CSV and the PNG are rebuilt from it (atomically: temp file + rename). A
resumed run first drops the rows written after the checkpoint it resumes from, so the log reads as one
uninterrupted run. TensorBoard / wandb go through accelerate's trackers (see ``trainer.py``).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from collabvla.io import atomic_write, atomic_write_text

METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"
LOSS_PNG = "loss_curve.png"


class MetricsLog:
    """Rows of ``{"step": int, ...}``; only the main process writes."""

    def __init__(self, run_dir: str | Path, *, enabled: bool = True):
        self.dir = Path(run_dir)
        self.path = self.dir / METRICS_JSONL
        self.enabled = enabled

    def rows(self) -> list[dict[str, Any]]:
        if not self.path.is_file():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:  # a row cut short by a kill: everything after it is also lost
                break
        return out

    def truncate_after(self, step: int) -> None:
        """Keep only rows up to ``step`` (a resumed run continues from there)."""
        if not self.enabled:
            return
        kept = [r for r in self.rows() if int(r["step"]) <= step]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))

    def append(self, row: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
            fh.flush()

    def write_csv(self) -> Path | None:
        if not self.enabled:
            return None
        rows = self.rows()
        if not rows:
            return None
        columns: list[str] = []
        for r in rows:
            columns += [k for k in r if k not in columns]

        def write(tmp: Path) -> None:
            with tmp.open("w", newline="") as fh:
                writer = csv.DictWriter(fh, fieldnames=columns)
                writer.writeheader()
                writer.writerows(rows)

        return atomic_write(self.dir / METRICS_CSV, write)

    def plot(self, loss_keys: tuple[str, ...], title: str) -> Path | None:
        """The loss curve (total and each term) against optimizer steps."""
        if not self.enabled:
            return None
        rows = self.rows()
        if not rows:
            return None
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        steps = [r["step"] for r in rows]
        for key in ("loss", *loss_keys):
            if key in rows[0]:
                ax.plot(steps, [r[key] for r in rows], label=key, linewidth=1.5 if key == "loss" else 1.0)
        ax.set_xlabel("optimizer step")
        ax.set_ylabel("loss")
        ax.set_yscale("log")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        try:
            return atomic_write(self.dir / LOSS_PNG, lambda tmp: fig.savefig(tmp, dpi=100))
        finally:
            plt.close(fig)


__all__ = ["LOSS_PNG", "METRICS_CSV", "METRICS_JSONL", "MetricsLog"]
