"""Turn a finished recipe run into a page for a repository (e.g. docs/results.md).

A run folder holds gigabytes of datasets and checkpoints and must not be committed; its report is
what readers need. `publish_results` copies the report's figures next to the page, rewrites their
links, and adds what a reader of a committed page cannot get from the run folder: the exact
command, the machine, the wall time, a one-line verdict per claim, and (when given) the rollout
media of every grid variant.
"""

from __future__ import annotations

import os
import platform
import re
import shlex
import shutil
from pathlib import Path
from typing import Any

from chi0.recipe.report import grid_table, success_bound
from chi0.utils import atomic_write_text, read_json
from chi0.utils.markdown import markdown_table

_IMAGE = re.compile(r"!\[([^\]]*)\]\(([^)]+)\)")
_SECTION = re.compile(r"<!-- chi0 section: ([\w.-]+) -->\n.*?<!-- /chi0 section: \1 -->\n", re.S)


def _machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}"


def _verdict_lines(claims: list[dict[str, Any]], bound: str | None = None) -> list[str]:
    """One line per claim. At the success floor or ceiling no detectable difference is quoted: with
    every variant at 0 % (or 100 %) the paired test has no discordant trials to size it from."""
    lines = []
    for c in claims:
        detectable = [x["mdd"] for x in c.get("comparisons", [])
                      if x.get("metric") == "success_rate" and x.get("mdd") is not None]
        tail = ""
        if bound is not None:
            tail = f" — every grid variant is at the success {bound}, so success cannot separate them"
        elif c["verdict"] == "inconclusive" and detectable:
            low, high = min(detectable), max(detectable)  # the smallest alone would oversell the weakest comparison
            size = f"{low:.0f}" if round(low) == round(high) else f"{low:.0f}–{high:.0f}"
            tail = f" — this run could detect success-rate differences of about {size} points or more, by comparison"
        if c.get("score_verdict"):
            tail += f"; by task score: **{c['score_verdict']}**"
        lines.append(f"- **Claim {c['claim']}** ({c['text']}): **{c['verdict']}**{tail}.")
    return lines


def _media_lines(media: dict[str, Any], page_dir: Path, media_dir: Path) -> list[str]:
    """A variant × (success, failure) table of the clips in `media` (`chi0.recipe.media` payload)."""
    by_variant: dict[str, dict[str, dict[str, Any]]] = {}
    for ex in media.get("examples", []):
        by_variant.setdefault(ex["variant"], {})[ex["kind"]] = ex
    kinds = list(dict.fromkeys(ex["kind"] for ex in media.get("examples", [])))
    lines = ["## What the trials look like", "",
             f"Per grid variant, the lowest-seed trial of each kind, re-run from its seed with a camera on "
             f"({'; '.join(kinds)}).", ""]
    rows = []
    for variant, examples in by_variant.items():
        cells = []
        for kind in kinds:
            ex = examples.get(kind)
            if not ex or not ex.get("path"):
                cells.append("— (no such trial)")
                continue
            src = Path(ex["path"])
            dst = media_dir / src.name
            if src.resolve() != dst.resolve():
                shutil.copyfile(src, dst)
            note = "" if ex.get("matches") in (True, None) else " (re-run differs from its record)"
            cells.append(f"![{variant} {kind}]({os.path.relpath(dst, page_dir)}) seed {ex.get('seed')}{note}")
        rows.append([variant, *cells])
    lines += markdown_table(["variant", *kinds], rows)
    return [*lines, ""]


def _run_label(run_dir: Path, command: str) -> str:
    """How the page names the run folder: as the quoted command's `--out` names it (the path a reader of
    the page would type), else by the folder's own name; never this machine's absolute path."""
    try:
        parts = shlex.split(command)
    except ValueError:
        parts = []
    for i, part in enumerate(parts[:-1]):
        if part == "--out":
            return parts[i + 1].rstrip("/")
    return run_dir.name


def publish_results(run_dir: str | os.PathLike[str], page: str | os.PathLike[str], *, command: str,
                    media: dict[str, Any] | None = None, notes: str | None = None) -> Path:
    """Write `page` from the finished run in `run_dir`; figures go to `<page stem>/` beside it.

    `command`: the exact command that made the run. `media`: the payload of
    `chi0.recipe.media.render_examples` (its `media.json`). `notes`: hand-written analysis, kept
    above the tables.
    """
    run_dir, page = Path(run_dir), Path(page)
    report_md = run_dir / "report.md"
    payload = _finished_report(run_dir)
    page.parent.mkdir(parents=True, exist_ok=True)
    assets = page.parent / page.stem
    assets.mkdir(exist_ok=True)

    def relink(match: re.Match[str]) -> str:
        alt, target = match.group(1), match.group(2)
        src = run_dir / target
        if not src.is_file():
            return match.group(0)
        shutil.copyfile(src, assets / src.name)
        return f"![{alt}]({os.path.relpath(assets / src.name, page.parent)})"

    text = report_md.read_text()
    for where in {str(run_dir.resolve()), str(run_dir)}:  # the report names its files by the run's own path
        if os.path.isabs(where):
            text = text.replace(where, _run_label(run_dir, command))
    body = _IMAGE.sub(relink, text).splitlines()
    if body and body[0].startswith("# "):
        body = body[1:]
    lines = ["# χ0 on the simulated benchmark: results", "",
             _made_by(command, payload), "", "## Verdicts", "", *_verdict_lines(payload["claims"], success_bound(payload["models"])), ""]
    if notes:
        lines += [notes.strip(), ""]
    if media:
        lines += _media_lines(media, page.parent, assets)
    lines += ["## The run's report", "", *body]
    # other runs' sections (`publish_section`) outlive a new main run
    kept = "".join(m.group(0) for m in _SECTION.finditer(page.read_text())) if page.is_file() else ""
    atomic_write_text(page, "\n".join(lines) + "\n" + ("\n" + kept if kept else ""))
    return page


def _made_by(command: str, payload: dict[str, Any]) -> str:
    """The line that says how a run was made: its command, this machine, its steps' time, when, which chi0."""
    seconds = sum(float(v) for v in payload.get("seconds", {}).values())
    return (f"Made by `{command}` on {_machine()}; {seconds / 3600:.1f} h of recipe steps; "
            f"finished {payload.get('finished_at', 'n/a')}, chi0 {payload.get('chi0_version', 'n/a')}.")


def _finished_report(run_dir: Path) -> dict[str, Any]:
    report_md, report_json = run_dir / "report.md", run_dir / "report.json"
    for path in (report_md, report_json):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no finished report in {run_dir} (run `chi0 demo` there to the end)")
    return read_json(report_json)


def publish_section(run_dir: str | os.PathLike[str], page: str | os.PathLike[str], *, name: str, title: str,
                    command: str, notes: str | None = None) -> Path:
    """Put a second finished run's headline into an existing page (the towel profile's into docs/results.md):
    its command, wall time, verdicts and ablation grid (chart and table), between markers named `name`, so that
    publishing it again replaces it and `publish_results` of the main run keeps it. The rest of the page is
    left as it is; the chart goes beside the page's own figures as `<name>_ablation_grid.png`."""
    run_dir, page = Path(run_dir), Path(page)
    if not re.fullmatch(r"[\w.-]+", name):
        raise ValueError(f"section name {name!r}: use letters, digits, '.', '-' or '_'")
    if not page.is_file():
        raise FileNotFoundError(f"{page}: no page to add the section to (publish the main run first)")
    payload = _finished_report(run_dir)
    assets = page.parent / page.stem
    assets.mkdir(exist_ok=True)
    chart = assets / f"{name}_ablation_grid.png"
    shutil.copyfile(run_dir / "ablation_grid.png", chart)
    models = payload["models"]
    lines = [f"<!-- chi0 section: {name} -->", f"## {title}", "",
             _made_by(command, payload), "", *_verdict_lines(payload["claims"], success_bound(models)), ""]
    if notes:
        lines += [notes.strip(), ""]
    lines += [f"![{title}: ablation grid]({os.path.relpath(chart, page.parent)})", "",
              *grid_table(models), "", f"<!-- /chi0 section: {name} -->", ""]
    section = "\n".join(lines)
    text = page.read_text()
    old = next((m for m in _SECTION.finditer(text) if m.group(1) == name), None)
    text = text[:old.start()] + section + text[old.end():] if old else text.rstrip("\n") + "\n\n" + section
    atomic_write_text(page, text)
    return page
