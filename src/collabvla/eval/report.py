"""Reports in the paper's layouts: Table 2 (simulation) and the real-world table, as Markdown, LaTeX, PNG.

- :func:`load_results` reads and checks one run's ``results.json`` (schema in docs/metrics.md).
- :func:`build_sim_table` lines several runs up in Table 2's shape: per task ``sr``/``len`` (Fetch tasks,
  then WidowX tasks, as ``collabvla.sim.names``), then ``Time/Dream`` with Time normalised across the runs
  by :func:`collabvla.eval.metrics.normalize_time` and averaged over tasks, Dream averaged over tasks.
- :func:`render_sim_markdown` / :func:`render_sim_latex` (booktabs, like the paper's table),
  :func:`plot_sr_per_task` (grouped bars) and :func:`plot_sr_vs_dream` (the trade-off scatter).
- :func:`read_real_world_sheet` reads a filled-in real-world sheet (CSV, columns in ``docs/metrics.md``);
  :func:`render_real_markdown` / :func:`render_real_latex` print the paper's real-world layout.

Every file is written atomically (temporary file, then rename), so a crash never leaves half a report.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from collabvla.eval.metrics import TierOutcome, normalize_time
from collabvla.io import atomic_write, atomic_write_json, atomic_write_text
from collabvla.sim.names import FETCH_TASKS, TASKS, WIDOWX_TASKS

# Table 2's column heads, two lines each.
TASK_LABELS: dict[str, tuple[str, str]] = {
    "pick_item": ("Pick", "Item"),
    "move_near": ("Move", "Near"),
    "open_close_drawer": ("Open/Close", "Drawer"),
    "stack_item": ("Stack", "Item"),
    "put_spoon_on_cloth": ("Put", "Spoon"),
    "put_carrot_on_plate": ("Put", "Carrot"),
    "stack_block": ("Stack", "Block"),
    "put_eggplant_in_basket": ("Put", "Eggplant"),
}
GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Fetch Robot", FETCH_TASKS),
    ("WidowX Robot", WIDOWX_TASKS),
)
DASH = "–"


# --------------------------------------------------------------------------------------------------------
# Reading and checking results.json
# --------------------------------------------------------------------------------------------------------


def _number(value: Any, where: str, *, allow_none: bool = False) -> float | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        expected = "a finite number or null" if allow_none else "a finite number"
        raise ValueError(f"{where}: expected {expected}, got {value!r}")
    return float(value)


def validate_results(results: Any, source: str = "results.json") -> dict[str, Any]:
    """Check the results.json schema (docs/metrics.md); raise ``ValueError`` naming the file and field that is wrong."""
    if not isinstance(results, dict):
        raise ValueError(f"{source}: expected a JSON object, got {type(results).__name__}")
    if not isinstance(results.get("model"), str) or not results["model"]:
        raise ValueError(f"{source}: field 'model' must be a non-empty string")
    tasks = results.get("tasks")
    if not isinstance(tasks, dict) or not tasks:
        raise ValueError(f"{source}: field 'tasks' must be a non-empty object of task -> metrics")
    for task, m in tasks.items():
        where = f"{source}: tasks.{task}"
        if not isinstance(m, dict):
            raise ValueError(f"{where}: expected an object with sr, len, time_s, dream, episodes")
        for key in ("sr", "len", "time_s", "dream", "episodes"):
            if key not in m:
                raise ValueError(f"{where}: missing field '{key}'")
        sr = _number(m["sr"], f"{where}.sr")
        if not 0 <= sr <= 100:
            raise ValueError(f"{where}.sr: expected a percentage in [0, 100], got {sr}")
        length = _number(m["len"], f"{where}.len")
        if not 0 <= length <= 1:
            raise ValueError(f"{where}.len: expected a fraction in [0, 1], got {length}")
        _number(m["time_s"], f"{where}.time_s", allow_none=True)
        _number(m["dream"], f"{where}.dream", allow_none=True)
        if isinstance(m["episodes"], bool) or not isinstance(m["episodes"], int) or m["episodes"] < 0:
            raise ValueError(f"{where}.episodes: expected an integer >= 0, got {m['episodes']!r}")
    variants = results.get("variants", {})
    if not isinstance(variants, dict):
        raise ValueError(f"{source}: field 'variants' must be an object of variant -> {{sr, episodes}}")
    for variant, m in variants.items():
        if not isinstance(m, dict) or "sr" not in m or "episodes" not in m:
            raise ValueError(f"{source}: variants.{variant}: expected an object with sr and episodes")
        _number(m["sr"], f"{source}: variants.{variant}.sr")
    return results


def load_results(path: str | os.PathLike[str]) -> dict[str, Any]:
    """One run's results: ``path`` is a run folder holding ``results.json``, or the JSON file itself."""
    p = Path(path)
    file = p / "results.json" if p.is_dir() else p
    if not file.is_file():
        where = f"no results.json in {p}" if p.is_dir() else f"no such file or folder: {p}"
        raise FileNotFoundError(where)
    try:
        results = json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{file}: not valid JSON ({exc})") from exc
    return validate_results(results, str(file))


# --------------------------------------------------------------------------------------------------------
# Table 2
# --------------------------------------------------------------------------------------------------------


@dataclass
class SimTable:
    """Table 2's content: models as rows; per task (sr, len); then Time (normalised mean) and Dream.
    ``tasks`` is in Table 2 order (Fetch tasks, WidowX tasks, then any others), the order of every view."""

    models: list[str]
    tasks: list[str]
    sr: dict[str, dict[str, float | None]]
    len: dict[str, dict[str, float | None]]
    time: dict[str, float | None]  # mean normalised Time over tasks (normalize_time's "mean")
    time_per_task: dict[str, dict[str, int | None]]
    dream: dict[str, float | None]  # mean of per-task Dream over the tasks that have one
    variants: dict[str, dict[str, dict[str, Any]]]


def _unique_names(results_list: Sequence[dict[str, Any]], labels: Sequence[str] | None) -> list[str]:
    names = list(labels) if labels is not None else [r["model"] for r in results_list]
    seen: dict[str, int] = {}
    out = []
    for name in names:
        seen[name] = seen.get(name, 0) + 1
        out.append(name if seen[name] == 1 else f"{name} ({seen[name]})")
    return out


def build_sim_table(results_list: Sequence[dict[str, Any]], labels: Sequence[str] | None = None) -> SimTable:
    """Line runs up in Table 2's shape. Tasks: those in any run, in ``TASKS`` order, then others by name;
    a run without a task shows "–" there. Repeated model names get " (2)", " (3)" ... appended."""
    if not results_list:
        raise ValueError("build_sim_table: expected at least one results.json")
    if labels is not None and len(labels) != len(results_list):
        raise ValueError(f"build_sim_table: {len(labels)} labels for {len(results_list)} results (one each)")
    models = _unique_names(results_list, labels)
    present = {t for r in results_list for t in r["tasks"]}
    tasks = [t for t in TASKS if t in present] + sorted(present - set(TASKS))
    sr = {m: {t: r["tasks"].get(t, {}).get("sr") for t in tasks} for m, r in zip(models, results_list, strict=True)}
    ln = {m: {t: r["tasks"].get(t, {}).get("len") for t in tasks} for m, r in zip(models, results_list, strict=True)}
    raw_time = {m: {t: r["tasks"][t]["time_s"] for t in r["tasks"]} for m, r in zip(models, results_list, strict=True)}
    norm = normalize_time(raw_time)
    dream: dict[str, float | None] = {}
    for m, r in zip(models, results_list, strict=True):
        values = [
            r["tasks"][t]["dream"] for t in tasks if t in r["tasks"] and r["tasks"][t]["dream"] is not None
        ]
        dream[m] = sum(values) / len(values) if values else None
    return SimTable(
        models=models,
        tasks=tasks,
        sr=sr,
        len=ln,
        time={m: norm[m]["mean"] for m in models},
        time_per_task={m: {t: norm[m].get(t) for t in tasks} for m in models},
        dream=dream,
        variants={m: dict(r.get("variants", {})) for m, r in zip(models, results_list, strict=True)},
    )


def _groups(tasks: Sequence[str]) -> list[tuple[str, list[str]]]:
    groups = [(name, [t for t in members if t in tasks]) for name, members in GROUPS]
    others = [t for t in tasks if t not in TASKS]
    if others:
        groups.append(("Other", others))
    return [(name, members) for name, members in groups if members]


def _label(task: str) -> tuple[str, str]:
    return TASK_LABELS.get(task, (task, ""))


def _fmt(value: float | None, digits: int) -> str:
    return DASH if value is None else f"{value:.{digits}f}"


def _best(values: dict[str, float | None], higher: bool) -> set[str]:
    """The models holding the best value of a column (ties included); nothing when fewer than two models
    have a value or when they all have the same one."""
    kept = {m: round(v, 6) for m, v in values.items() if v is not None}
    if len(set(kept.values())) < 2:
        return set()
    target = max(kept.values()) if higher else min(kept.values())
    return {m for m, v in kept.items() if v == target}


def _time_dream(table: SimTable, model: str, bold_time: bool, bold_dream: bool, bold: str) -> str:
    time = table.time[model]
    t = DASH if time is None else f"{time:.0f}"
    d = _fmt(table.dream[model], 1)
    return (bold % t if bold_time else t) + "/" + (bold % d if bold_dream else d)


def _cells(table: SimTable, bold: str) -> dict[str, list[str]]:
    """Formatted row cells per model: sr/len per task (best bold), then Time/Dream."""
    rows: dict[str, list[str]] = {m: [] for m in table.models}
    for task in table.tasks:
        for metric, digits in ((table.sr, 1), (table.len, 2)):
            column = {m: metric[m][task] for m in table.models}
            best = _best(column, higher=True)
            for m in table.models:
                text = _fmt(column[m], digits)
                rows[m].append(bold % text if m in best else text)
    best_time, best_dream = _best(table.time, higher=False), _best(table.dream, higher=False)
    for m in table.models:
        rows[m].append(_time_dream(table, m, m in best_time, m in best_dream, bold))
    return rows


def _notes(table: SimTable) -> list[str]:
    notes = [
        "SR: success rate (%); LEN: mean fraction of subgoals completed; Time: per-task clipped-percentile "
        "normalisation of successful episodes' wall time across the models shown "
        "(5 = fastest, 95 = slowest), "
        "averaged over tasks; Dream: asks per successful episode (collaborative) or reasoning generations "
        "(otherwise), averaged over tasks. Best per column in bold."
    ]
    if len(table.models) == 1:
        notes.append("Only one model: Time has nothing to be normalised against, so every task scores 5.")
    return notes


def render_sim_markdown(table: SimTable) -> str:
    """Table 2 as Markdown: a robot line above the head, task columns ``sr``/``len``, then Time/Dream."""
    groups = _groups(table.tasks)
    robots = "; ".join(
        f"**{name}**: " + ", ".join(" ".join(_label(t)).strip() for t in ts) for name, ts in groups
    )
    head = ["Method"]
    for _, ts in groups:
        for t in ts:
            head += [f"{' '.join(_label(t)).strip()} sr", "len"]
    head.append("Time/Dream")
    rows = _cells(table, "**%s**")
    lines = [
        robots,
        "",
        "| " + " | ".join(head) + " |",
        "|" + "|".join(["---"] + [":-:"] * (len(head) - 1)) + "|",
    ]
    lines += ["| " + " | ".join([m] + rows[m]) + " |" for m in table.models]
    lines += [""] + [f"_{n}_" for n in _notes(table)]
    return "\n".join(lines) + "\n"


def render_variants_markdown(table: SimTable) -> str:
    """SR (%) per episode variant (pooled over tasks), models as rows; episode counts in parentheses."""
    variants = sorted({v for m in table.models for v in table.variants[m]})
    if not variants:
        return ""
    lines = ["| Method | " + " | ".join(f"{v} sr" for v in variants) + " |", "|---|" + ":-:|" * len(variants)]
    for m in table.models:
        cells = []
        for v in variants:
            entry = table.variants[m].get(v)
            cells.append(DASH if entry is None else f"{float(entry['sr']):.1f} ({int(entry['episodes'])})")
        lines.append("| " + " | ".join([m] + cells) + " |")
    return "\n".join(lines) + "\n"


def render_faults_markdown(results: list[dict[str, Any]]) -> str:
    """The injected-fault episodes of each run that has them (``collabvla eval --fault``; its ``faults`` block):
    SR over all its episodes and, over those that got every drop, SR, asks per episode, asks after the last drop
    and the share that asked after it. Empty when no run has faults."""
    rows = [r for r in results if r.get("faults")]
    if not rows:
        return ""
    lines = [
        "| Method | fault | episodes | SR | tested | tested SR | asks | asks after | asked after (%) |",
        "|---|---|:-:|:-:|:-:|:-:|:-:|:-:|:-:|",
    ]
    for r in rows:
        f, t = r["faults"], r["faults"]["faulted"]
        cells = [f"{float(t[k]):.1f}" if k in t else DASH for k in ("sr", "asks", "asks_after", "asked_after")]
        lines.append(f"| {r['model']} | {f['fault']} | {f['episodes']} | {float(f['sr']):.1f} | {t['episodes']} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


_LATEX_SPECIALS = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}


def latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIALS.get(c, c) for c in text)


def render_sim_latex(table: SimTable, caption: str = "Results on Collab-Sim.") -> str:
    """Table 2 as a booktabs LaTeX table (needs ``booktabs`` and ``multirow``), laid out like the paper's."""
    groups = _groups(table.tasks)
    ordered = [t for _, ts in groups for t in ts]
    n = 2 * len(ordered)
    out = [
        r"\begin{table*}[t]",
        r"\centering",
        r"\small",
        r"\setlength{\tabcolsep}{4pt}",
        rf"\caption{{{latex_escape(caption)}}}",
        r"\label{tab:collab_sim}",
        rf"\begin{{tabular}}{{l *{{{n}}}{{c}} c}}",
        r"\toprule",
    ]
    head = [r"\multirow{3}{*}{Methods}"]
    rules, col = [], 2
    for name, ts in groups:
        head.append(rf"\multicolumn{{{2 * len(ts)}}}{{c}}{{\textbf{{{latex_escape(name)}}}}}")
        rules.append(rf"\cmidrule(lr){{{col}-{col + 2 * len(ts) - 1}}}")
        col += 2 * len(ts)
    head.append(r"\multirow{2}{*}{{\footnotesize\itshape Time/Dream}}")
    out += [" & ".join(head) + r" \\", " ".join(rules)]
    for line in (0, 1):
        cells = [""] + [rf"\multicolumn{{2}}{{c}}{{{latex_escape(_label(t)[line])}}}" for t in ordered] + [""]
        out.append(" & ".join(cells) + r" \\")
    out.append(" ".join(rf"\cmidrule(lr){{{2 + 2 * i}-{3 + 2 * i}}}" for i in range(len(ordered))))
    out.append(" & ".join([""] + ["sr & len"] * len(ordered) + [""]) + r" \\")
    out.append(r"\midrule")
    rows = _cells(table, r"\textbf{%s}")
    for m in table.models:
        cells = [c.replace(DASH, "$-$") for c in rows[m]]
        out.append(" & ".join([latex_escape(m)] + cells) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}", r"\end{table*}"]
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------------------------------------
# Plots (matplotlib's object API with the Agg canvas: no pyplot, no display)
# --------------------------------------------------------------------------------------------------------


def new_figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Any, path: str | os.PathLike[str]) -> Path:
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))


def plot_sr_per_task(table: SimTable, path: str | os.PathLike[str]) -> Path:
    """Grouped bars: SR (%) per task, one bar per model (a missing task draws no bar)."""
    fig = new_figure(max(6.0, 1.1 * len(table.tasks) + 2), 3.8)
    ax = fig.add_subplot()
    width = 0.8 / len(table.models)
    for i, m in enumerate(table.models):
        xs = [
            j + (i - (len(table.models) - 1) / 2) * width
            for j, t in enumerate(table.tasks)
            if table.sr[m][t] is not None
        ]
        ys = [table.sr[m][t] for t in table.tasks if table.sr[m][t] is not None]
        ax.bar(xs, ys, width=width, label=m)
    ax.set_xticks(
        range(len(table.tasks)), [" ".join(_label(t)).strip() for t in table.tasks], rotation=30, ha="right"
    )
    ax.set_ylabel("SR (%)")
    ax.set_ylim(0, 100)
    ax.set_title("Success rate per task")
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return save_png(fig, path)


def plot_sr_vs_dream(table: SimTable, path: str | os.PathLike[str]) -> Path:
    """The effectiveness-efficiency trade-off: mean SR over tasks against Dream, one point per model.
    A model without Dream (the paper's "-") is drawn hollow at Dream = 0."""
    fig = new_figure(5.0, 4.0)
    ax = fig.add_subplot()
    for i, m in enumerate(table.models):  # colour i: the same colour as the model's bars
        srs = [v for v in table.sr[m].values() if v is not None]
        mean_sr = sum(srs) / len(srs) if srs else 0.0
        d = table.dream[m]
        x = 0.0 if d is None else d
        ax.scatter([x], [mean_sr], s=60, facecolors="none" if d is None else f"C{i}", edgecolors=f"C{i}")
        ax.annotate(
            m + (" (no Dream)" if d is None else ""),
            (x, mean_sr),
            textcoords="offset points",
            xytext=(5, 5),
            fontsize="small",
        )
    ax.set_xlabel("Dream (asks or reasoning generations per successful episode)")
    ax.set_ylabel("mean SR over tasks (%)")
    ax.set_ylim(0, 100)
    ax.set_xlim(left=-0.2)
    ax.set_title("SR vs Dream")
    return save_png(fig, path)


# --------------------------------------------------------------------------------------------------------
# Real-world sheet and table
# --------------------------------------------------------------------------------------------------------

SHEET_COLUMNS_REQUIRED = ("model", "family", "tier")
SHEET_COLUMNS_OPTIONAL = ("arm", "trial", "credit", "completed")
_TRUE, _FALSE = {"1", "true", "yes", "y"}, {"0", "false", "no", "n"}


def read_real_world_sheet(path: str | os.PathLike[str]) -> list[TierOutcome]:
    """Read a filled-in real-world sheet: one row per (model, family, arm, trial, tier) with ``credit``
    (points) and/or ``completed`` (1/0, true/false, yes/no); an empty cell means "not given"."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such sheet: {p}")
    with p.open(newline="") as f:
        reader = csv.DictReader(f)
        columns = [c.strip().lower() for c in (reader.fieldnames or [])]
        missing = [c for c in SHEET_COLUMNS_REQUIRED if c not in columns]
        if missing:
            raise ValueError(
                f"{p}: missing column(s) {', '.join(missing)}; the header must hold "
                f"{', '.join(SHEET_COLUMNS_REQUIRED)} and credit and/or completed"
            )
        if "credit" not in columns and "completed" not in columns:
            raise ValueError(f"{p}: needs a 'credit' or a 'completed' column")
        unknown = [c for c in columns if c not in SHEET_COLUMNS_REQUIRED + SHEET_COLUMNS_OPTIONAL]
        if unknown:
            raise ValueError(f"{p}: unknown column(s) {', '.join(unknown)}")
        outcomes = []
        for line, row in enumerate(reader, start=2):
            cells = {k.strip().lower(): (v or "").strip() for k, v in row.items() if k is not None}
            try:
                outcomes.append(_outcome_from_cells(cells))
            except ValueError as exc:
                raise ValueError(f"{p}, line {line}: {exc}") from exc
    if not outcomes:
        raise ValueError(f"{p}: the sheet has no rows")
    return outcomes


def _outcome_from_cells(cells: dict[str, str]) -> TierOutcome:
    credit: float | None = None
    if cells.get("credit"):
        try:
            credit = float(cells["credit"])
        except ValueError:
            raise ValueError(f"credit: expected a number of points, got {cells['credit']!r}") from None
    completed: bool | None = None
    flag = cells.get("completed", "").lower()
    if flag:
        if flag not in _TRUE | _FALSE:
            raise ValueError(f"completed: expected 1/0, true/false or yes/no, got {cells['completed']!r}")
        completed = flag in _TRUE
    trial = "-".join(x for x in (cells.get("arm", ""), cells.get("trial", "")) if x) or "1"
    return TierOutcome(
        cells["model"], cells["family"], cells["tier"], trial=trial, credit=credit, completed=completed
    )


def _real_layout(scores: dict[str, dict[str, dict[str, float | int]]]) -> tuple[list[str], list[str]]:
    models = list(scores)
    families: list[str] = []
    for m in models:
        families += [f for f in scores[m] if f != "avg" and f not in families]
    return models, families


def _real_cell(scores: dict[str, Any], model: str, family: str) -> tuple[str, str]:
    entry = scores[model].get(family)
    return (DASH, DASH) if entry is None else (f"{entry['sr']:.1f}", f"{entry['score']:.1f}")


def render_real_markdown(scores: dict[str, dict[str, dict[str, float | int]]]) -> str:
    """The paper's real-world table: families as rows, a (SR, Score) pair per model, then the average."""
    models, families = _real_layout(scores)
    head = "| Family | " + " | ".join(f"{m} SR | {m} Score" for m in models) + " |"
    lines = [head, "|---|" + ":-:|" * (2 * len(models))]
    for fam in families + ["avg"]:
        cells = [c for m in models for c in _real_cell(scores, m, fam)]
        name = "**Avg.**" if fam == "avg" else fam
        lines.append("| " + " | ".join([name] + cells) + " |")
    lines += [
        "",
        "_SR: fully completed tier instances per trial (0-4); Score: summed tier credit "
        "(Basic 10, Distractors 20, Clarification 30, Long-horizon 40) in [0, 100]; means over trials._",
    ]
    return "\n".join(lines) + "\n"


def render_real_latex(scores: dict[str, dict[str, dict[str, float | int]]]) -> str:
    models, families = _real_layout(scores)
    out = [
        r"\begin{table}[t]",
        r"\centering",
        r"\small",
        r"\setlength{\tabcolsep}{6pt}",
        r"\caption{Results on real tasks.}",
        r"\label{tab:real}",
        rf"\begin{{tabular}}{{l *{{{2 * len(models)}}}{{c}}}}",
        r"\toprule",
        r"\multirow{2}{*}{Methods} & "
        + " & ".join(rf"\multicolumn{{2}}{{c}}{{{latex_escape(m)}}}" for m in models)
        + r" \\",
        " ".join(rf"\cmidrule(lr){{{2 + 2 * i}-{3 + 2 * i}}}" for i in range(len(models))),
        " & " + " & ".join(["SR & Score"] * len(models)) + r" \\",
        r"\midrule",
    ]
    for fam in families:
        cells = [c.replace(DASH, "$-$") for m in models for c in _real_cell(scores, m, fam)]
        out.append(" & ".join([latex_escape(fam)] + cells) + r" \\")
    out.append(r"\midrule")
    cells = [c.replace(DASH, "$-$") for m in models for c in _real_cell(scores, m, "avg")]
    out.append(" & ".join([r"\textbf{Avg.}"] + cells) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------------


def write_sim_report(table: SimTable, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write ``table2.md``, ``table2.tex``, ``sr_per_task.png`` and ``sr_vs_dream.png`` into ``out_dir``."""
    out = Path(out_dir)
    markdown = render_sim_markdown(table)
    variants = render_variants_markdown(table)
    if variants:
        markdown += "\nSR by episode variant (pooled over tasks; episodes in parentheses):\n\n" + variants
    return {
        "markdown": atomic_write_text(out / "table2.md", markdown),
        "latex": atomic_write_text(out / "table2.tex", render_sim_latex(table)),
        "sr_per_task": plot_sr_per_task(table, out / "sr_per_task.png"),
        "sr_vs_dream": plot_sr_vs_dream(table, out / "sr_vs_dream.png"),
    }


def write_real_report(scores: dict[str, Any], out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write ``real_world.md``, ``real_world.tex`` and the scores as ``real_world.json`` into ``out_dir``."""
    out = Path(out_dir)
    return {
        "markdown": atomic_write_text(out / "real_world.md", render_real_markdown(scores)),
        "latex": atomic_write_text(out / "real_world.tex", render_real_latex(scores)),
        "json": atomic_write_json(out / "real_world.json", scores, indent=2, end="\n"),
    }
