"""The README's results section, written from the committed reference summaries only.

    python -m experiments.results            # print the block
    python -m experiments.results --write    # put it into README.md between its markers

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


def replace_block(text: str, new: str) -> str:
    if BEGIN not in text or END not in text:
        raise SystemExit(f"README.md has no {BEGIN} ... {END} markers")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return head + new.rstrip("\n") + tail


def main(args: argparse.Namespace) -> int:
    new = block()
    if not args.write:
        sys.stdout.write(new)
        return 0
    readme = ROOT / "README.md"
    readme.write_text(replace_block(readme.read_text(), new))
    print(f"results: wrote the block into {readme}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.results", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help="rewrite README.md's results block")
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
