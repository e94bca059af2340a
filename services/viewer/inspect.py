"""What a viewer `.rrd` holds: entities, rows and components, and whether the system's views are fed.

    python -m services.viewer.inspect run.rrd             # table of entities; exit 1 if a required one is missing
    python -m services.viewer.inspect run.rrd --no-drives # for a run without the actuator

Reads the file with the `rerun` CLI next to this Python (`rerun rrd verify`, `rerun rrd print`), so
it checks exactly what the Rerun viewer would load. The end-to-end test of `make up` uses
`check()`; the viewer's own tests use it too, and read drawn values back with `rows()` and
`static()` (Rerun's own chunk reader, `rerun.chunk.RrdReader`), and the viewer's per-key counts
(received, gaps, rejected, dropped) with `viewer_table()`.
"""
from __future__ import annotations

import argparse
import fnmatch
import os
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

RERUN = str(Path(sys.executable).with_name("rerun"))
_BLUEPRINT_PATHS = ("/view/", "/container/", "/viewport", "/time_panel", "/blueprint_panel", "/selection_panel",
                    "/top_panel")
_CHUNK = re.compile(r"^Chunk\(\S+\) with (\d+) rows \([^)]*\) - (\S+) - data columns: \[(.*)\]\s*$")


@dataclass
class Entity:
    rows: int = 0
    components: set[str] = field(default_factory=set)


def _run(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.setdefault("RERUN_ANALYTICS", "0")  # hint only; tests also run `rerun analytics disable` in a temp home
    return subprocess.run([RERUN, *args], capture_output=True, text=True, env=env, timeout=120)


def verify(path: str | Path) -> tuple[bool, str]:
    """`rerun rrd verify`: can this Rerun load the file, footers included?"""
    p = _run("rrd", "verify", str(path))
    return p.returncode == 0, (p.stdout + p.stderr).strip()


def entities(path: str | Path) -> dict[str, Entity]:
    """Entity path -> rows and components, for the data (not the blueprint) of an .rrd."""
    p = _run("rrd", "print", str(path))
    if p.returncode != 0:
        raise RuntimeError(f"rerun rrd print {path} failed: {p.stderr.strip()[-2000:]}")
    out: dict[str, Entity] = {}
    for line in p.stdout.splitlines():
        m = _CHUNK.match(line)
        # Chunks of the blueprint store interleave with the data's; their paths are Rerun's own.
        if m and not m.group(2).startswith(_BLUEPRINT_PATHS):
            rows, entity, cols = int(m.group(1)), m.group(2), m.group(3)
            e = out.setdefault(entity, Entity())
            e.rows += rows
            e.components.update(c.rsplit("@", 1)[-1] for c in cols.split())
    return out


def timelines(path: str | Path) -> dict[str, int]:
    """Timeline name -> number of chunks indexed by it (`rerun rrd stats`), blueprint's excluded."""
    p = _run("rrd", "stats", str(path))
    if p.returncode != 0:
        raise RuntimeError(f"rerun rrd stats {path} failed: {p.stderr.strip()[-2000:]}")
    out: dict[str, int] = {}
    lines = p.stdout.splitlines()
    if "Num chunks per index" not in lines:
        return out
    for line in lines[lines.index("Num chunks per index") + 2:]:
        name, sep, count = line.partition(": ")
        if not sep or not count.strip().replace(" ", "").isdigit():
            break
        if name != "blueprint":
            out[name] = int(count.replace(" ", ""))
    return out


def _chunks(path: str | Path, entity: str):
    import rerun.chunk as rrc

    for chunk in rrc.RrdReader(path).stream().filter(content=entity):
        if chunk.entity_path == entity:
            yield chunk


def rows(path: str | Path, entity: str, component: str, index: str = "wall_time") -> list[tuple[int, list]]:
    """What was drawn on `entity`: (index value, value of `component`) per row, in index order.

    `index` is a timeline (`wall_time` in ns since the epoch, `sim_time` in ns); `component` a
    column such as `Scalars:scalars` or `Transform3D:translation`. Static rows are left out.
    """
    import pyarrow as pa

    out: list[tuple[int, list]] = []
    for chunk in _chunks(path, entity):
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names or index not in batch.schema.names:
            continue
        times = batch.column(index).cast(pa.int64()).to_pylist()
        out += [(t, v) for t, v in zip(times, batch.column(component).to_pylist()) if v is not None]
    return sorted(out, key=lambda r: r[0])


def viewer_table(path: str | Path) -> dict[str, dict[str, int]]:
    """The per-key counts (received, gaps, rejected, dropped) of the last /status/viewer panel drawn."""
    from services.viewer.recording import STATUS_TABLE_HEADER

    text = rows(path, "/status/viewer", "TextDocument:text")[-1][1][0]
    header = [h.strip() for h in STATUS_TABLE_HEADER.strip("|").split("|")]
    out = {}
    for line in text.splitlines():
        m = re.match(r"^\| `([^`]+)` \|(.*)\|$", line)
        if m:
            out[m.group(1)] = dict(zip(header[1:], map(int, m.group(2).split("|"))))
    return out


def static(path: str | Path, entity: str, component: str) -> list:
    """The static value(s) of `component` on `entity` (e.g. a series' `SeriesLines:names`)."""
    out = []
    for chunk in _chunks(path, entity):
        if chunk.is_static:
            batch = chunk.to_record_batch()
            if component in batch.schema.names:
                out += [v for v in batch.column(component).to_pylist() if v is not None]
    return out


# (entity pattern, component prefix, what it shows); every pattern needs one matching entity with rows.
TWIN = [
    ("/world/twin/*", "Transform3D:", "twin body poses (tsc/twin/tf)"),
    ("/world/twin/*/geom/*", "", "twin geometry (tsc/twin/scene or the MJCF)"),
    ("/plots/joint/*/twin", "Scalars:", "twin joints"),
    ("/plots/task/wheel_deg/*", "Scalars:", "wheel angle per twin"),
    ("/plots/task/wheel_deg/target", "Scalars:", "wheel target"),
    ("/plots/task/palm_dist_m/*", "Scalars:", "palm distances l_l, l_r per twin"),
    ("/plots/joint/*/limits", "Scalars:", "joint limits"),
    ("/status/key", "TextDocument:", "colour key"),
    ("/plots/reward/twin/*", "Scalars:", "reward terms of the twin"),
]
SHELF = [
    ("/plots/shelf/raw_counts", "Scalars:", "shelf raw counts"),
    ("/plots/joint/*/shelf", "Scalars:", "shelf filtered angles"),
    ("/plots/joint/*/shelf_raw", "Scalars:", "shelf raw (calibrated, unfiltered) angles"),
    ("/status/shelf", "TextDocument:", "shelf status"),
]
GHOST = [("/world/ghost/*", "Transform3D:", "demonstrator's ghost poses"),
         ("/world/ghost/*/geom/*", "", "ghost geometry")]
LEARNER = [
    ("/plots/reward/learner/*/*", "Scalars:", "learner reward terms"),
    ("/plots/episode/return/*", "Scalars:", "episode returns"),
]
DRIVES = [
    ("/plots/joint/*/command", "Scalars:", "actuator command"),
    ("/plots/joint/*/actual", "Scalars:", "actuator actual"),
    ("/world/drives/command/*", "Transform3D:", "commanded drive pose"),
    ("/world/drives/actual/*", "Transform3D:", "actual drive pose"),
    ("/status/actuator", "TextDocument:", "actuator status"),
]
VIEWER = [("/status/viewer", "TextDocument:", "viewer status")]


def check(path: str | Path, shelf: bool = True, ghost: bool = True, learner: bool = True,
          drives: bool = True, reward_terms: tuple[str, ...] = ()) -> list[str]:
    """What is missing from a viewer recording (empty list: all there)."""
    ok, text = verify(path)
    if not ok:
        return [f"rerun rrd verify failed: {text[-1000:]}"]
    ents = entities(path)
    wanted = TWIN + VIEWER + (SHELF if shelf else []) + (GHOST if ghost else []) + \
        (LEARNER if learner else []) + (DRIVES if drives else [])
    wanted += [(f"/plots/reward/*/{t}", "Scalars:", f"reward term {t}") for t in reward_terms]
    wanted += [(f"/plots/reward/*/*/{t}", "Scalars:", f"reward term {t}") for t in reward_terms]
    missing = []
    by_term: dict[str, bool] = {}
    for pattern, component, what in wanted:
        found = any(fnmatch.fnmatchcase(name, pattern) and e.rows > 0 and
                    any(c.startswith(component) for c in e.components) for name, e in ents.items())
        term = what.removeprefix("reward term ") if what.startswith("reward term ") else None
        if term is not None:
            by_term[term] = by_term.get(term, False) or found
            continue
        if not found:
            missing.append(f"{what}: no entity {pattern} with {component or 'data'}")
    missing += [f"reward term {t}: no entity /plots/reward/**/{t}" for t, found in by_term.items() if not found]
    return missing


def main(args: argparse.Namespace) -> int:
    ents = entities(args.rrd)
    for name in sorted(ents):
        print(f"{ents[name].rows:8d}  {name}  [{' '.join(sorted(ents[name].components))}]")
    missing = check(args.rrd, shelf=not args.no_shelf, ghost=not args.no_ghost, learner=not args.no_learner,
                    drives=not args.no_drives, reward_terms=tuple(args.reward_term))
    for m in missing:
        print(f"MISSING {m}")
    print(f"{len(ents)} entities; {'all required views fed' if not missing else f'{len(missing)} missing'}")
    return 1 if missing else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.viewer.inspect", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("rrd", help="the viewer's .rrd file")
    parser.add_argument("--no-shelf", action="store_true", help="do not require the shelf's streams")
    parser.add_argument("--no-ghost", action="store_true", help="do not require the ghost (no MJCF given)")
    parser.add_argument("--no-learner", action="store_true", help="do not require the learner's streams")
    parser.add_argument("--no-drives", action="store_true", help="do not require the actuator's streams")
    parser.add_argument("--reward-term", action="append", default=[], metavar="NAME",
                        help="require this reward term (r_o, r_d, r_p, r1, r2, r3), repeatable")
    return parser


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
