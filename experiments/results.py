"""The README's results section, written from the committed reference summaries only.

    python -m experiments.results            # print the block
    python -m experiments.results --write    # put it into README.md between its markers (and the
                                             # demo sweep's table into docs/paper.md between its own)

Every figure the README quotes under "Results" comes from here, so a test (tests/test_results.py) can
regenerate the block from recordings/reference/*/summary.json and find it in the README unchanged.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "recordings" / "reference"
COMPARE = "compare-success"           # the comparison's reference run (make compare, issue 30's protocol)
BEGIN, END = "<!-- RESULTS:begin (python -m experiments.results --write) -->", "<!-- RESULTS:end -->"
# Issue 30's sweep of the demonstrator's imperfections (shelf:offset=D, shelf:pace=S): its table in docs/paper.md
SWEEP = "demo-sweep"
SWEEP_PAGE = ROOT / "docs" / "paper.md"
SWEEP_BEGIN = "<!-- SECTION:demo-sweep (generated: python -m experiments.results --write) -->"
SWEEP_END = "<!-- /SECTION:demo-sweep -->"


def _pct(v: list[float]) -> str:
    return f"{100 * v[0]:.0f} % [{100 * v[1]:.0f}, {100 * v[2]:.0f}]"


def _med(v: list[float]) -> str:
    f = lambda x: "n/r" if not math.isfinite(x) else f"{x:.0f}"  # noqa: E731
    return f"{f(v[0])} [{f(v[1])}, {f(v[2])}]"


def _minutes(summary: dict) -> str:
    s = summary.get("wall_s_sessions", [summary["wall_s"]])
    text = f"{sum(s) / 60:.0f} min"
    return text if len(s) < 2 else text + f" ({' + '.join(f'{x / 60:.0f}' for x in s)}: resumed)"


def success_cell(c: dict) -> str:
    """paper-like success of any evaluation, its median episodes, and strict success where any."""
    text = _pct(c["ever_paper"])
    if c["ever_paper"][0] > 0:
        text += f", {_med(c['episodes_to_paper'])} ep"
    if c["ever_strict"][0] > 0:
        text += f"; strict {_pct(c['ever_strict'])}"
    return text


def compare_block(summary: dict) -> list[str]:
    demos = summary["demos"]
    cells = {(c["method"], c["demo"]): c for c in summary["table"]}
    methods = list(dict.fromkeys(c["method"] for c in summary["table"]))
    p = summary["protocol"]
    lines = ["| method | no demo | " + " | ".join(demos) + " |", "|---|" + "---|" * (1 + len(demos))]
    for m in methods:
        row = [f"*{m}*" if cells.get((m, "-"), next(c for c in summary["table"] if c["method"] == m))["baseline"]
               else m]
        row.append(success_cell(cells[(m, "-")]) if (m, "-") in cells else "")
        row += [success_cell(cells[(m, d)]) if (m, d) in cells else "" for d in demos]
        lines.append("| " + " | ".join(row) + " |")
    own = ", ".join(f"{m} {o['episodes']}" for m, o in (summary.get("settings") or {}).items() if "episodes" in o)
    lines += ["", f"{len(summary['seeds'])} seeds per cell, up to {summary['episodes']} episodes"
                  + (f" ({own})" if own else "") + "; "
                  f"all {p['starts']} noise-free starts hold the goal 1 s (paper-like "
                  f"{p['criteria']['paper']['wheel_deg']:g} deg / {1000 * p['criteria']['paper']['palms_m']:g} mm, strict "
                  f"{p['criteria']['strict']['wheel_deg']:g} / {1000 * p['criteria']['strict']['palms_m']:g}); 95 % "
                  f"intervals (n/r: not reached). {_minutes(summary)} on 2 cores."]
    return lines


def paper_lines() -> list[str]:
    out = []
    for name, label in (("exp1-300ep", "exp1 (Table 2)"), ("exp2-500ep", "exp2 (Table 4)")):
        path = REFERENCE / name / "summary.json"
        if not path.exists():
            continue
        pct = json.loads(path.read_text())["comparison"]["pct"]
        figs = ", ".join(f"{k} {v['ours_pct']:+.1f} % ({v['paper_pct']:+.2f})" for k, v in pct.items())
        out.append(f"- [{label}](recordings/reference/{name}/report.md), TSC vs DDPG, ours (paper's): {figs}.")
    return out


def wrapped(lines: list[str], width: int = 120) -> list[str]:
    """Prose lines wrapped (docs keep lines under 200 characters), table rows and blanks as they are."""
    import textwrap
    out = []
    for line in lines:
        if line.startswith("|") or not line:
            out.append(line)
        else:
            indent = "  " if line.startswith("- ") else ""
            out += textwrap.wrap(line, width, subsequent_indent=indent, break_on_hyphens=False)
    return out


def block(root: Path = REFERENCE) -> str:
    summary = json.loads((root / COMPARE / "summary.json").read_text())
    lines = [BEGIN, *wrapped([*compare_block(summary), "", *paper_lines()]), END]
    return "\n".join(lines) + "\n"


def _setting(demo: str) -> tuple[int, float, str]:
    """(row order, value, label) of a sweep's demo: the shelf:oracle control (offset 0, pace 1), then
    shelf:offset=D by D, then shelf:pace=S by S, then any other."""
    kind, _, value = demo.removeprefix("shelf:").partition("=")
    if demo == "shelf:oracle":
        return 0, 0.0, "offset 0 deg = pace 1x (`shelf:oracle`)"
    if kind == "offset" and value:
        return 1, float(value), f"offset {value} deg"
    if kind == "pace" and value:
        return 2, float(value), f"pace {value}x"
    return 3, 0.0, f"`{demo}`"


def sweep_block(summary: dict) -> list[str]:
    """The sweep's table: a row per demo setting (its mean error against the oracle over its takes),
    a column per method that uses the demo; the demo-free methods once, below."""
    cells = {(c["method"], c["demo"]): c for c in summary["table"]}
    methods = list(dict.fromkeys(c["method"] for c in summary["table"]))
    with_demo = [m for m in methods if any((m, d) in cells for d in summary["demos"])]
    demos = sorted(summary["demos"], key=lambda d: _setting(d)[:2])
    lines = ["| setting | demo error, deg | " + " | ".join(f"*{m}*" if cells.get((m, demos[0]), {}).get("baseline")
                                                          else m for m in with_demo) + " |",
             "|---|---|" + "---|" * len(with_demo)]
    for d in demos:
        row = [_setting(d)[2], f"{summary['demo_error_deg'][d]:.2f}"]
        row += [success_cell(cells[(m, d)]) if (m, d) in cells else "" for m in with_demo]
        lines.append("| " + " | ".join(row) + " |")
    free = [f"{m} {success_cell(cells[(m, '-')])}" for m in methods if (m, "-") in cells]
    p = summary["protocol"]
    lines += ["", (f"Without a demo (every row alike): {'; '.join(free)}. " if free else "")
              + f"{len(summary['seeds'])} seeds per cell (seed s on take s % {summary['takes_per_variant']}), "
              f"up to {summary['episodes']} episodes, stopping at {p['stop_on']} success; paper-like success "
              f"({p['criteria']['paper']['wheel_deg']:g} deg / {1000 * p['criteria']['paper']['palms_m']:g} mm), "
              f"its median episodes, and strict where any; 95 % intervals (n/r: not reached). {_minutes(summary)} "
              f"on 2 cores ([report](../recordings/reference/{SWEEP}/report.md))."]
    return lines


def sweep(root: Path = REFERENCE) -> str | None:
    """The sweep's generated section of docs/paper.md (None: no sweep reference committed)."""
    path = root / SWEEP / "summary.json"
    if not path.exists():
        return None
    lines = [SWEEP_BEGIN, *wrapped(sweep_block(json.loads(path.read_text()))), SWEEP_END]
    return "\n".join(lines) + "\n"


def replace_block(text: str, new: str, begin: str = BEGIN, end: str = END, page: str = "README.md") -> str:
    if begin not in text or end not in text:
        raise SystemExit(f"{page} has no {begin} ... {end} markers")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return head + new.rstrip("\n") + tail


def main(args: argparse.Namespace) -> int:
    new, swept = block(), sweep()
    if not args.write:
        sys.stdout.write(new + (swept or ""))
        return 0
    readme = ROOT / "README.md"
    readme.write_text(replace_block(readme.read_text(), new))
    print(f"results: wrote the block into {readme}")
    if swept:
        SWEEP_PAGE.write_text(replace_block(SWEEP_PAGE.read_text(), swept, SWEEP_BEGIN, SWEEP_END,
                                            str(SWEEP_PAGE.relative_to(ROOT))))
        print(f"results: wrote the sweep's table into {SWEEP_PAGE}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.results", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help="rewrite README.md's results block")
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
