"""The house rules, as tests: services meet only on the bus, and every key is named once.

- The import contracts live in pyproject.toml ([tool.importlinter]) and are checked with
  import-linter, which reads every import statement, the lazy ones inside functions included.
- A `"tsc/...` string literal outside schemas/topics.py is a key named twice: services use the
  registry's names (topics.PLAN_CANDIDATE, topics.demo_key(take), ...). Gymnasium ids such as
  `tsc/BHRSteer-v0` name environments, not keys, and are allowed.
"""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PRODUCTION = ("services", "twin", "schemas")
REGISTRY = ROOT / "schemas" / "topics.py"
GYM_ID = re.compile(r"^tsc/[A-Z]\w*-v\d+$")


def test_import_contracts_hold():
    lint = Path(sys.executable).parent / "lint-imports"
    r = subprocess.run([str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout, r.stdout[-4000:]


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                ids.add(id(first.value))
    return ids


def key_literals(path: Path, root: Path = ROOT) -> list[str]:
    """`file:line: literal` for every string (or f-string head) that starts with `tsc/` and is no gym id."""
    tree = ast.parse(path.read_text(), str(path))
    docs = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        text = None
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            text = node.value
        elif isinstance(node, ast.JoinedStr) and node.values and isinstance(node.values[0], ast.Constant):
            text = str(node.values[0].value) + "{...}"
            for v in node.values:  # the f-string's own pieces are not separate literals
                docs.add(id(v))
        if text is not None and text.startswith("tsc/") and not GYM_ID.match(text):
            found.append(f"{path.relative_to(root)}:{node.lineno}: {text!r}")
    return found


def test_no_key_literal_outside_the_registry():
    found = []
    for folder in PRODUCTION:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path != REGISTRY and "gen" not in path.parts:
                found += key_literals(path)
    assert not found, "keys named outside schemas/topics.py:\n" + "\n".join(found)


def test_the_key_literal_check_can_fail(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text('"""tsc/x in a docstring is fine."""\nA = "tsc/plan/candidate"\nB = f"tsc/log/{A}"\n'
                   'C = "tsc/BHRSteer-v0"\n')
    found = key_literals(bad, root=tmp_path)
    assert [f.split(": ", 1)[1] for f in found] == ["'tsc/plan/candidate'", "'tsc/log/{...}'"], found


def test_readme_picture_is_generated_from_the_registry():
    from schemas import topics
    readme = (ROOT / "README.md").read_text()
    assert topics.picture() in readme, f"README.md's picture is stale: run `{topics.REGENERATE}`"


def test_every_producer_consumer_and_client_is_a_service():
    from schemas import topics
    services = {p.name for p in (ROOT / "services").iterdir() if (p / "__main__.py").exists()}
    named = {t.producer for t in topics.TOPICS} | {c for t in topics.TOPICS for c in t.consumers}
    named |= {s.server for s in topics.SERVICES} | {c for s in topics.SERVICES for c in s.clients}
    named |= set(topics.TAKES_EVERYTHING)
    assert named - {"any"} <= services, sorted(named - {"any"} - services)
