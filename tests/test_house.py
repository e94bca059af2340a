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
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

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


# ---- who talks to whom, read from the code ---------------------------------------------------
# The registry's producers, consumers, servers and clients draw the README's picture, give the
# conductor its wait list and the access control its rules. Here they are derived from each
# service's code (every file in services/<name>/ and every first-party module it imports, lazily
# or not: services/bus.py, twin/remote.py, learning/...) and compared both ways, so the picture
# cannot say what the code does not do, nor leave out what it does.

# Calls that name a key, by method: what the caller does on that key. The key is the first
# argument (or keyword key/keyexpr/keyexprs).
BUS_CALLS = {
    "subscribe": "consumes", "subscribe_raw": "consumes", "raw_drain": "consumes", "declare_subscriber": "consumes",
    "publisher": "produces", "publish": "produces", "declare_publisher": "produces", "put": "produces",
    "serve": "serves", "declare_queryable": "serves",
    "call": "queries", "call_until": "queries", "querier": "queries", "declare_querier": "queries", "get": "queries",
    "watch_alive": "alive", "alive": "alive", "declare_token": "alive",
}
# services.bus's classes built directly (the replay's TypedPublisher): the key is the second argument.
BUS_CLASSES = {"TypedPublisher": "produces", "Querier": "queries", "RawDrain": "consumes"}
KEY_KEYWORDS = ("key", "keyexpr", "keyexprs", "key_expr")
# The registry's own key builders: a take's or a service's key in a family.
KEY_BUILDERS = {"demo_key": "DEMO", "log_key": "LOG", "clock_key": "CLOCK"}
# Receivers that are a bus or a zenoh session, by the names the code gives them: only on these does
# a call whose key is not a registry name count (as a key chosen at run time), and only on these
# does `get` count at all (dict.get(topics.X) is a lookup, not a query).
BUS_NAMES = {"bus", "session"}
# Shared code whose calls with a key that is not a registry name are wrappers: the key is their
# caller's, and the scan reads it where they are called. Their calls with registry names (Bus.log on
# tsc/log/<service>, the liveliness token) are every importer's.
WRAPPERS = ("services/bus.py",)
# Services whose keys come at run time (arguments, the recording, the registry's tables), so the
# registry lists them under no key for that: what each does, and why. The scan checks each still does.
RUNTIME_KEYS = {
    "recorder": ({"consumes"}, "records --topics (default tsc/**)"),
    "foxglove": ({"consumes"}, "forwards --keys (default tsc/**)"),
    "audit": ({"consumes", "serves"}, "subscribes to the protected keys and declares every queryable only so "
              "that its zenoh sees, and counts, what the access control refuses; it reads none of it"),
    "replay": ({"produces"}, "puts what a recording holds, under replay/ (topics.TOOLS)"),
    "tsc": ({"consumes", "produces"}, "the console: echo, hz and pub take the key the user names"),
}
# Services that take every stream (tsc/**) besides topics.TAKES_EVERYTHING, which the picture names.
ALSO_TAKE_EVERYTHING = {
    "foxglove": "the optional bridge (topics.OPTIONAL) forwards every stream: the picture draws it off the bus",
    "tsc": "the console: `tsc topics --live` measures every stream's rate, `tsc nodes` keeps tsc/clock/offset/*",
}
# Liveliness (tsc/@alive/<service>) has no producers or consumers in the registry: each identity holds
# its own token (services/bus.py) and anyone may watch (the actuator its --mirror-source, the conductor
# everyone): derived, not compared.


class Use(NamedTuple):
    role: str          # consumes, produces, serves, queries, alive
    key: str | None    # the registry key (topics.ALL, topics.ALIVE included); None: chosen at run time
    where: str         # file:line


class _Source:
    """One parsed file: its tree, each node's parent, and the names it gives schemas.topics."""

    def __init__(self, path: Path):
        self.path = path
        self.tree = ast.parse(path.read_text(), str(path))
        self.parent = {c: p for p in ast.walk(self.tree) for c in ast.iter_child_nodes(p)}
        self.topics_as = {"schemas.topics"}       # dotted names that are the registry module
        self.from_topics: dict[str, str] = {}     # local name -> registry attribute
        for node in ast.walk(self.tree):
            if isinstance(node, ast.ImportFrom) and node.module == "schemas" and not node.level:
                self.topics_as |= {a.asname or a.name for a in node.names if a.name == "topics"}
            elif isinstance(node, ast.ImportFrom) and node.module == "schemas.topics" and not node.level:
                self.from_topics |= {a.asname or a.name: a.name for a in node.names}
            elif isinstance(node, ast.Import):
                self.topics_as |= {a.asname for a in node.names if a.name == "schemas.topics" and a.asname}


_SCOPES = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)


def _scope_nodes(scope: ast.AST):
    """The nodes of one scope, not those of the functions and classes defined in it."""
    todo = list(ast.iter_child_nodes(scope))
    while todo:
        node = todo.pop()
        yield node
        if not isinstance(node, (*_SCOPES, ast.ClassDef)):
            todo.extend(ast.iter_child_nodes(node))


def _element(value: ast.AST, path: tuple[int, ...]) -> list[ast.AST] | None:
    """The expressions a tuple-unpacking target at `path` takes from `value` (None: cannot tell)."""
    if not path:
        return [value]
    if isinstance(value, (ast.Tuple, ast.List)) and path[0] < len(value.elts) \
            and not any(isinstance(e, ast.Starred) for e in value.elts):
        return _element(value.elts[path[0]], path[1:])
    if isinstance(value, ast.IfExp):
        body, orelse = _element(value.body, path), _element(value.orelse, path)
        return None if body is None or orelse is None else body + orelse
    return None


def _target_paths(target: ast.AST, name: str, path: tuple[int, ...] = ()):
    if isinstance(target, ast.Name) and target.id == name:
        yield path
    elif isinstance(target, (ast.Tuple, ast.List)):
        for i, elt in enumerate(target.elts):
            yield from _target_paths(elt, name, path + (i,))


def _bindings(scope: ast.AST, name: str) -> list[ast.AST | None] | None:
    """What `name` is bound to in `scope` (None in the list: something the scan cannot read, such as
    a parameter or a loop variable); None when the scope does not bind it at all."""
    found: list[ast.AST | None] = []
    if isinstance(scope, _SCOPES):
        a = scope.args
        if name in {x.arg for x in (*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg) if x}:
            found.append(None)
    for node in _scope_nodes(scope):
        if isinstance(node, ast.Assign):
            for target in node.targets:
                for path in _target_paths(target, name):
                    found.extend(_element(node.value, path) or [None])
        elif isinstance(node, (ast.AnnAssign, ast.NamedExpr)) and isinstance(node.target, ast.Name) \
                and node.target.id == name and node.value is not None:
            found.append(node.value)
        elif isinstance(node, (ast.For, ast.AsyncFor, ast.comprehension, ast.AugAssign)) \
                and any(True for _ in _target_paths(node.target, name)):
            found.append(None)
        elif isinstance(node, (ast.With, ast.AsyncWith)) and any(
                True for item in node.items if item.optional_vars is not None
                for _ in _target_paths(item.optional_vars, name)):
            found.append(None)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.name == name:
            found.append(None)
        elif isinstance(node, (ast.Import, ast.ImportFrom)) and any(
                (a.asname or a.name.split(".")[0]) == name for a in node.names):
            found.append(None)
    return found or None


def resolve_key(node: ast.AST, src: _Source, depth: int = 0) -> set[str | None]:
    """The registry keys an expression may be: topics.X, topics.demo_key(...), an f-string or a
    local variable built from them, a list of them; None in the set for any part that is not."""
    from schemas import topics
    if depth > 8:
        return {None}
    if isinstance(node, ast.Attribute) and ast.unparse(node.value) in src.topics_as:
        value = getattr(topics, node.attr, None)
        return {value} if isinstance(value, str) else {None}
    if isinstance(node, ast.Call):
        f = node.func
        attr = (f.attr if isinstance(f, ast.Attribute) and ast.unparse(f.value) in src.topics_as
                else src.from_topics.get(f.id) if isinstance(f, ast.Name) else None)
        return {getattr(topics, KEY_BUILDERS[attr])} if attr in KEY_BUILDERS else {None}
    if isinstance(node, ast.JoinedStr):   # f"{prefix}/{topics.ALL}", f"{topics.ALIVE}/{name}"
        named = set()
        for part in node.values:
            if isinstance(part, ast.FormattedValue):
                named |= resolve_key(part.value, src, depth + 1) - {None}
        return named or {None}
    if isinstance(node, ast.IfExp):
        return resolve_key(node.body, src, depth + 1) | resolve_key(node.orelse, src, depth + 1)
    if isinstance(node, (ast.List, ast.Tuple, ast.Set)):
        return set().union(*(resolve_key(e, src, depth + 1) for e in node.elts))
    if isinstance(node, ast.Starred):
        return resolve_key(node.value, src, depth + 1)
    if isinstance(node, ast.Attribute):   # cfg.topics, args.keys: their defaults, and what else is given
        return {None}.union(*(resolve_key(v, src, depth + 1) for v in _defaults(src, node.attr)))
    if isinstance(node, ast.Name):
        if node.id in src.from_topics:
            value = getattr(topics, src.from_topics[node.id], None)
            return {value} if isinstance(value, str) else {None}
        scope = src.parent.get(node)
        while scope is not None:   # the innermost function that binds it, else the module
            if isinstance(scope, (*_SCOPES, ast.Module)):
                bound = _bindings(scope, node.id)
                if bound is not None:
                    return set().union(*(resolve_key(v, src, depth + 1) if v is not None else {None}
                                         for v in bound))
            scope = src.parent.get(scope)
    return {None}


def _defaults(src: _Source, name: str) -> list[ast.AST]:
    """The defaults this file gives an option or a field called `name`: add_argument("--name",
    default=...) and a class attribute `name = ...` (a config dataclass's field)."""
    found = []
    for node in ast.walk(src.tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "add_argument":
            kw = {k.arg: k.value for k in node.keywords}
            flags = [a.value for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            dest = kw["dest"].value if isinstance(kw.get("dest"), ast.Constant) else next(
                (f.lstrip("-").replace("-", "_") for f in flags if f.startswith("--")), None)
            if dest == name and "default" in kw:
                found.append(kw["default"])
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name) \
                        and item.target.id == name and item.value is not None:
                    found.append(item.value)
                elif isinstance(item, ast.Assign) and any(isinstance(t, ast.Name) and t.id == name
                                                           for t in item.targets):
                    found.append(item.value)
    return found


def _bus_like(node: ast.AST) -> bool:
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "liveliness":
        return True
    name = node.attr if isinstance(node, ast.Attribute) else node.id if isinstance(node, ast.Name) else ""
    return name.lstrip("_") in BUS_NAMES


@lru_cache(maxsize=None)   # services/bus.py and the twin are every service's: read them once
def bus_uses(path: Path, root: Path = ROOT) -> list[Use]:
    """Every call in one file that subscribes, publishes, serves, queries or watches liveliness on a
    key: the registry key(s) it names, or None where the key is chosen at run time."""
    from schemas import topics
    src, uses = _Source(path), []
    for node in ast.walk(src.tree):
        if not isinstance(node, ast.Call):
            continue
        f, kw = node.func, {k.arg: k.value for k in node.keywords}
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
        if isinstance(f, ast.Attribute) and name in BUS_CALLS:
            role, index, on_bus = BUS_CALLS[name], 0, _bus_like(f.value)
        elif name in BUS_CLASSES:
            role, index, on_bus = BUS_CLASSES[name], 1, True
        else:
            continue
        arg = node.args[index] if len(node.args) > index else next(
            (kw[k] for k in KEY_KEYWORDS if k in kw), None)
        if arg is None:
            continue
        keys = resolve_key(arg, src)
        named = keys - {None}
        if not on_bus and (not named or name == "get"):
            continue   # not a bus: a CAN network's subscribe, a dict's get
        where = f"{path.relative_to(root)}:{node.lineno}"
        for key in sorted(named):
            uses.append(Use("alive" if key == topics.ALIVE else role, key, where))
        if None in keys and on_bus:
            uses.append(Use(role, None, where))
    return uses


@lru_cache(maxsize=None)
def _imports(path: Path, root: Path) -> frozenset[Path]:
    """The first-party files `path` imports (packages' __init__.py included), lazy imports too."""
    rel = path.relative_to(root)
    package = rel.parent.parts
    wanted: list[tuple[str, ...]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            wanted += [tuple(a.name.split(".")) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else ()
            mod = base + tuple(node.module.split(".")) if node.module else base
            wanted += [mod] + [mod + (a.name,) for a in node.names]
    found = set()
    for parts in wanted:
        for n in range(1, len(parts) + 1):
            for candidate in (root.joinpath(*parts[:n]).with_suffix(".py"), root.joinpath(*parts[:n], "__init__.py")):
                if candidate.is_file() and candidate.relative_to(root).parts[0] not in (".venv", "tests"):
                    found.add(candidate)
    return frozenset(found)


def service_uses(folder: Path, root: Path = ROOT) -> list[Use]:
    """What one service does on the bus: its own files, and every first-party module they import."""
    seen, todo = set(), sorted(folder.rglob("*.py"))
    while todo:
        path = todo.pop()
        if path not in seen:
            seen.add(path)
            todo += sorted(_imports(path, root) - seen)
    uses: list[Use] = []
    for path in sorted(seen):
        wrapper = path.relative_to(root).as_posix() in WRAPPERS
        uses += [u for u in bus_uses(path, root) if not (wrapper and u.key is None)]
    return uses


def registry_drift(uses: dict[str, list[Use]], registry) -> list[str]:
    """Where the registry (TOPICS, SERVICES, TAKES_EVERYTHING) and the derived uses disagree, both ways."""
    problems = []
    topic_keys = {t.key for t in registry.TOPICS}
    service_keys = {s.key for s in registry.SERVICES}

    def who(role: str, key: str) -> dict[str, str]:
        return {name: next(u.where for u in us if u.role == role and u.key == key)
                for name, us in sorted(uses.items()) if any(u.role == role and u.key == key for u in us)}

    for t in registry.TOPICS:
        code = who("consumes", t.key)
        for name, where in code.items():
            if name not in t.consumers:
                problems.append(f"{name}: subscribes to {t.key} ({where}), but the registry's consumers of it "
                                f"are {list(t.consumers)}")
        for name in t.consumers:
            if name not in code:
                problems.append(f"{name}: the registry lists it as a consumer of {t.key}, but its code never "
                                f"subscribes to it")
        code = who("produces", t.key)
        for name, where in code.items():
            if t.producer not in ("any", name):
                problems.append(f"{name}: publishes {t.key} ({where}), but the registry's producer of it is "
                                f"{t.producer}")
        if t.producer == "any" and not code:
            problems.append(f"{t.key}: anyone may publish it, says the registry, but no service's code does")
        elif t.producer != "any" and t.producer not in code:
            problems.append(f"{t.producer}: the registry names it the producer of {t.key}, but its code never "
                            f"publishes it")
    for s in registry.SERVICES:
        for role, listed, what in (("serves", (s.server,), "server"), ("queries", s.clients, "clients")):
            code = who(role, s.key)
            for name, where in code.items():
                if name not in listed and "any" not in listed:
                    problems.append(f"{name}: {role} {s.key} ({where}), but the registry's {what} of it: "
                                    f"{', '.join(listed) or 'none'}")
            for name in listed:
                if name not in code and name != "any":
                    problems.append(f"{name}: the registry names it {'the server' if role == 'serves' else 'a client'}"
                                    f" of {s.key}, but its code never {role} it")
    everything = {name: next(u.where for u in us if u.role == "consumes" and u.key == registry.ALL)
                  for name, us in uses.items() if any(u.role == "consumes" and u.key == registry.ALL for u in us)}
    for name in sorted(set(registry.TAKES_EVERYTHING) - set(everything)):
        problems.append(f"{name}: topics.TAKES_EVERYTHING lists it, but its code never subscribes to {registry.ALL}")
    for name, where in sorted(everything.items()):
        if name not in registry.TAKES_EVERYTHING and name not in ALSO_TAKE_EVERYTHING:
            problems.append(f"{name}: subscribes to {registry.ALL} ({where}), but topics.TAKES_EVERYTHING "
                            f"does not list it")
    for name in sorted(set(ALSO_TAKE_EVERYTHING) & set(uses) - set(everything)):
        problems.append(f"{name}: ALSO_TAKE_EVERYTHING says it takes every stream, but its code never "
                        f"subscribes to {registry.ALL}: drop it there")
    for name, us in sorted(uses.items()):
        exempt = RUNTIME_KEYS.get(name, (set(), ""))[0]
        runtime = {u.role for u in us if u.key is None and u.role != "alive"}
        for u in us:
            if u.key is None and u.role != "alive" and u.role not in exempt:
                problems.append(f"{name}: {u.role} a key the scan cannot read ({u.where}): name it from the "
                                f"registry (topics.X), or say why in RUNTIME_KEYS")
            elif u.key is not None and u.key not in (registry.ALL, registry.ALIVE) and not (
                    u.key in topic_keys if u.role in ("consumes", "produces") else
                    u.key in service_keys if u.role in ("serves", "queries") else True):
                problems.append(f"{name}: {u.role} {u.key} ({u.where}), which the registry has not as a "
                                f"{'topic' if u.role in ('consumes', 'produces') else 'queryable'}")
        for role in sorted(exempt - runtime):
            problems.append(f"{name}: RUNTIME_KEYS says it {role} keys given at run time, but the scan "
                            f"finds none: drop that from RUNTIME_KEYS")
    return problems


def service_folders(root: Path = ROOT) -> dict[str, Path]:
    return {p.name: p for p in sorted((root / "services").iterdir()) if (p / "__main__.py").exists()}


def test_the_registry_says_what_the_code_does():
    """Every consumer, producer, server and client in schemas/topics.py is one the code has, and the
    other way round: the README's picture, the conductor's wait and the access control follow."""
    from schemas import topics
    uses = {name: service_uses(folder) for name, folder in service_folders().items()}
    # The console's queries (tsc teach, perform, forget) are a person's: it joins as the operator for them.
    uses["operator"] = uses.get("operator", []) + [u for u in uses["tsc"] if u.role == "queries"]
    uses["tsc"] = [u for u in uses["tsc"] if u.role != "queries"]
    problems = registry_drift(uses, topics)
    assert not problems, ("schemas/topics.py and the services' code disagree (fix the registry, then "
                          "regenerate the docs' sections with `python -m schemas.topics`):\n" + "\n".join(problems))


def test_the_subscription_scan_can_fail(tmp_path):
    """The derivation on a tiny service: registry names through a helper module, a tuple unpacked from
    a conditional and an option's default, keys given at run time; a CAN network's subscribe and a
    dict's get are no bus. Then the comparison, both ways, against a registry that says otherwise."""
    import dataclasses
    import types
    from schemas import topics
    svc = tmp_path / "services" / "probe"
    svc.mkdir(parents=True)
    (tmp_path / "services" / "__init__.py").write_text("")
    (svc / "__init__.py").write_text("")
    (svc / "__main__.py").write_text(
        "from schemas import topics\n"
        "from services.probe import helper\n"
        "def main(bus, args, network, seen):\n"
        "    bus.subscribe(topics.PLAN_VERDICT, print)\n"
        "    key, msg = (topics.ESTOP, 1) if args.stop else (topics.ESTOP_RELEASE, 2)\n"
        "    bus.publisher(key).put(msg)\n"
        "    network.subscribe(0x80, print)\n"
        "    seen.get(topics.RUN_SUMMARY)\n"
        "    bus.subscribe_raw(args.key, print)\n"
        "    helper.take(bus)\n"
        "    bus.raw_drain(args.keys, 10)\n"
        "def build_parser(p):\n"
        "    p.add_argument('--keys', nargs='+', default=[topics.ALL])\n")
    (svc / "helper.py").write_text(
        "from schemas import topics\n"
        "def take(bus):\n"
        "    return bus.call(topics.SHELF_TAKE, None), bus.watch_alive(f'{topics.ALIVE}/sim', print)\n")
    uses = service_uses(svc, root=tmp_path)
    assert len(uses) == 8 and {(u.role, u.key) for u in uses} == {
        ("consumes", topics.PLAN_VERDICT), ("produces", topics.ESTOP), ("produces", topics.ESTOP_RELEASE),
        ("consumes", None), ("queries", topics.SHELF_TAKE), ("alive", topics.ALIVE), ("consumes", topics.ALL)}, uses
    assert {u.where for u in uses if u.key == topics.SHELF_TAKE} == {"services/probe/helper.py:3"}

    # A registry in which the probe is in none of these roles, and `ghost` is in all of them.
    def topic(key, **kw):
        return dataclasses.replace(topics.topic(key), **kw)
    registry = types.SimpleNamespace(
        ALL=topics.ALL, ALIVE=topics.ALIVE, TAKES_EVERYTHING=(),
        TOPICS=(topic(topics.PLAN_VERDICT, producer="ghost", consumers=("ghost",)),
                topic(topics.ESTOP_RELEASE, producer="ghost", consumers=()), topic(topics.ESTOP, consumers=())),
        SERVICES=(dataclasses.replace(topics.service(topics.SHELF_TAKE), server="ghost", clients=("ghost",)),))
    problems = registry_drift({"probe": uses}, registry)
    expected = [
        f"probe: subscribes to {topics.PLAN_VERDICT} (services/probe/__main__.py:4), but the registry's "
        f"consumers of it are ['ghost']",
        f"ghost: the registry lists it as a consumer of {topics.PLAN_VERDICT}, but its code never subscribes to it",
        f"ghost: the registry names it the producer of {topics.PLAN_VERDICT}, but its code never publishes it",
        f"probe: publishes {topics.ESTOP_RELEASE} (services/probe/__main__.py:6), but the registry's producer "
        f"of it is ghost",
        f"ghost: the registry names it the producer of {topics.ESTOP_RELEASE}, but its code never publishes it",
        f"probe: queries {topics.SHELF_TAKE} (services/probe/helper.py:3), but the registry's clients of it: ghost",
        f"ghost: the registry names it a client of {topics.SHELF_TAKE}, but its code never queries it",
        f"ghost: the registry names it the server of {topics.SHELF_TAKE}, but its code never serves it",
        "probe: consumes a key the scan cannot read (services/probe/__main__.py:9): name it from the registry "
        "(topics.X), or say why in RUNTIME_KEYS",
        "probe: consumes a key the scan cannot read (services/probe/__main__.py:11): name it from the registry "
        "(topics.X), or say why in RUNTIME_KEYS",
        f"probe: subscribes to {topics.ALL} (services/probe/__main__.py:11), but topics.TAKES_EVERYTHING does "
        f"not list it",
    ]
    assert sorted(problems) == sorted(expected), "\n".join(problems)
