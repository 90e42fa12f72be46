"""No script or test reaches a private name of another module: what they need, the owning module
offers under a public name. A static check over scripts/ and tests/: an attribute `x._name`
(single underscore) read or written, or named as a string to getattr, setattr, hasattr,
delattr or monkeypatch.setattr, is an offence unless `x` is self, cls or super() or `_name` is
defined in the same file (a def, a class or an assignment of its own). And the package's
modules import each other without circles (the edges: imports run when a module loads)."""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
FILES = sorted([*ROOT.glob("scripts/*.py"), *ROOT.glob("tests/*.py")])

# Private names of the libraries this project builds on, reached on purpose where no public
# name gives the same: each is MJX's or Brax's, none this project's (checked below).
THIRD_PARTY = {
    "_impl": "mujoco.mjx's Data and Model: the JAX implementation's fields (contacts, "
             "solver_niter, mesh_convex) have no public accessor",
    "_COLLISION_FUNC": "mujoco.mjx's collision table, which the mend patches and must leave "
                       "as it was",
    "_capsule_convex": "mujoco.mjx's own capsule-mesh contact, which the mend replaces and is "
                       "timed against (also the mend's name in a collision.py from before "
                       "capsule_contacts, which bench_contact.py --against may load)",
    "_PMAP_AXIS_NAME": "Brax's pmap axis, on which the replicated state must be placed",
}
ACCESSORS = {"getattr", "setattr", "hasattr", "delattr"}


def private(name) -> bool:
    return isinstance(name, str) and name.startswith("_") and not name.startswith("__")


def own_names(tree) -> set:
    """Names the file defines itself: defs, classes, assigned names and arguments, and
    attributes it assigns on self."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.arg):
            names.add(node.arg)
        elif (isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store)
              and isinstance(node.value, ast.Name) and node.value.id == "self"):
            names.add(node.attr)
    return names


def is_own_receiver(node) -> bool:
    if isinstance(node, ast.Name):
        return node.id in ("self", "cls")
    return (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
            and node.func.id == "super")


def reaches(source: str) -> list:
    """[(line, name, what)] of every private name the source reaches on another module's
    object."""
    tree = ast.parse(source)
    own = own_names(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and private(node.attr):
            if node.attr not in own and not is_own_receiver(node.value):
                found.append((node.lineno, node.attr, ast.unparse(node)))
        elif isinstance(node, ast.Call) and len(node.args) >= 2:
            func = node.func
            called = func.id if isinstance(func, ast.Name) else (
                func.attr if isinstance(func, ast.Attribute) else None)
            name = node.args[1].value if isinstance(node.args[1], ast.Constant) else None
            if called in ACCESSORS and private(name) and name not in own:
                found.append((node.lineno, name, ast.unparse(node)[:80]))
    return found


def test_the_check_finds_what_it_is_for():
    assert [n for _, n, _ in reaches("from shaper.sim import cpu\ncpu.CpuBackend(s)._batch(4)")] \
        == ["_batch"]
    assert [n for _, n, _ in reaches("import m\nmonkeypatch.setattr(m, '_cache', {})")] \
        == ["_cache"]
    assert [n for _, n, _ in reaches("x = getattr(obj, '_hidden', None)")] == ["_hidden"]
    assert reaches("class A:\n    def _f(self):\n        return self._g\n"
                   "    def h(self):\n        return A()._f()") == []
    assert reaches("def _helper():\n    pass\nimport mod\nmod._helper = _helper") == []
    assert reaches("x.__class__.__name__; super()._private") == []


def test_no_script_or_test_reaches_a_private_name_of_another_module():
    offences, used = [], set()
    for path in FILES:
        rel = path.relative_to(ROOT).as_posix()
        for line, name, what in reaches(path.read_text()):
            if name in THIRD_PARTY:
                used.add(name)
                continue
            offences.append(f"{rel}:{line}: {what}")
    assert offences == [], "private names reached (make them public in their module):\n" + \
        "\n".join(offences)
    # An allowance nothing needs any more is removed with the last use.
    assert set(THIRD_PARTY) == used


@pytest.mark.parametrize("name", sorted(THIRD_PARTY))
def test_the_allowed_private_names_are_not_this_projects(name):
    # A name of the project's own under an allowance would let a reach into it pass.
    for path in sorted((ROOT / "shaper").rglob("*.py")):
        tree = ast.parse(path.read_text())
        assert name not in own_names(tree), f"{path.relative_to(ROOT)} defines {name}"


def module_imports(path: pathlib.Path) -> set:
    """The shaper modules a file of shaper/ imports when it is loaded (its top-level imports;
    an import inside a function runs later and is not an edge), as dotted names."""
    tree = ast.parse(path.read_text())
    found = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "shaper"}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                and node.module.split(".")[0] == "shaper":
            # `from shaper import rules` names a module; `from shaper.rules import X`, a name in one.
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found.add(sub if module_path(sub) is not None else node.module)
    return found


def module_path(name: str):
    base = ROOT.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def first_cycle(graph: dict):
    """One import cycle of `graph` ({module: modules it imports}) as a list, or None."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == "open":
                return stack[stack.index(n):] + [n]
            if n not in state and (cycle := visit(n)):
                return cycle
        state[m] = "done"
        stack.pop()
        return None
    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            return cycle
    return None


def test_the_cycle_check_finds_a_planted_cycle():
    assert first_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert first_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_the_package_imports_without_circles():
    graph = {}
    for path in sorted((ROOT / "shaper").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        graph[name] = module_imports(path) - {name}
    assert first_cycle(graph) is None, " -> ".join(first_cycle(graph))


# The fast tier (`pytest -m "not slow"`) reaches every module of shaper/ and every script: each
# is imported by a test file that has tests not marked slow. Read from the sources, not run.
TESTS = ROOT / "tests"


def is_slow(node) -> bool:
    """Whether a decorator or pytestmark value is (or lists) pytest.mark.slow."""
    if isinstance(node, (ast.List, ast.Tuple)):
        return any(is_slow(item) for item in node.elts)
    return ast.unparse(node) in ("pytest.mark.slow", "mark.slow")


def has_fast_tests(tree) -> bool:
    """Whether the test file has a test function (module-level or in a class) not marked slow,
    in a file whose pytestmark is not slow."""
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "pytestmark" for t in node.targets):
            if is_slow(node.value):
                return False
    functions = [n for n in tree.body if isinstance(n, ast.FunctionDef)]
    functions += [f for c in tree.body if isinstance(c, ast.ClassDef)
                  for f in c.body if isinstance(f, ast.FunctionDef)]
    return any(f.name.startswith("test") and not any(is_slow(d) for d in f.decorator_list)
               for f in functions)


def package_modules() -> set:
    """Every module of shaper/ by dotted name ("shaper", "shaper.sim", "shaper.sim.cpu")."""
    names = set()
    for path in (ROOT / "shaper").rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        names.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def scripts_named(tree) -> set:
    """The scripts a source reaches: `import evolve` (scripts/ on sys.path),
    script_module("evolve"), or a path "evolve.py" / ".../scripts/evolve.py" (not in a
    docstring)."""
    scripts = {p.stem for p in (ROOT / "scripts").glob("*.py")}
    docstrings = {id(n.body[0].value) for n in ast.walk(tree)
                  if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef)) and n.body
                  and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names} & scripts
        elif (isinstance(node, ast.Call) and ast.unparse(node.func).endswith("script_module")
              and node.args and isinstance(node.args[0], ast.Constant)):
            found |= {node.args[0].value} & scripts
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str)
              and id(node) not in docstrings):
            name = node.value.rpartition("/")[2]
            if name.endswith(".py") and name[:-3] in scripts:
                found.add(name[:-3])
    return found


def reached(tree, helpers: dict) -> set:
    """Modules of shaper/ the test file imports (`from shaper.sim import cpu` counts
    shaper.sim.cpu, shaper.sim and shaper) and scripts it reaches, itself or through a
    function of tests/helpers.py or tests/run_helpers.py it imports (helpers: {name: scripts})."""
    modules = package_modules()
    found, scripts = set(), scripts_named(tree)
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            scripts |= {s for a in node.names for s in helpers.get((node.module, a.name), ())}
        for name in names:
            parts = name.split(".")
            found |= {".".join(parts[:i]) for i in range(1, len(parts) + 1)} & modules
    return found | {f"scripts/{s}.py" for s in scripts}


def helper_scripts() -> dict:
    """{(helper module, function): scripts its body reaches} for tests/'s non-test modules."""
    found = {}
    for path in TESTS.glob("*.py"):
        if not path.name.startswith(("test_", "conftest")):
            for node in ast.parse(path.read_text()).body:
                if isinstance(node, ast.FunctionDef):
                    found[(path.stem, node.name)] = scripts_named(node)
    return found


def fast_tier_reaches() -> dict:
    """{module or script: [test files with fast tests that reach it]}."""
    helpers = helper_scripts()
    reach = {}
    for path in sorted(TESTS.glob("test_*.py")):
        tree = ast.parse(path.read_text())
        # This file names scripts in its own examples: it reaches none.
        if path.name != "test_hygiene.py" and has_fast_tests(tree):
            for name in reached(tree, helpers):
                reach.setdefault(name, []).append(path.name)
    return reach


def test_the_tier_check_reads_marks_and_imports():
    slow_file = ast.parse("import pytest\npytestmark = [pytest.mark.slow]\ndef test_a(): pass")
    slow_tests = ast.parse("import pytest\n@pytest.mark.slow\ndef test_a(): pass\n"
                           "class TestB:\n    @pytest.mark.slow\n    def test_c(self): pass")
    fast = ast.parse("import pytest\n@pytest.mark.slow\ndef test_a(): pass\n"
                     "@pytest.mark.parametrize('x', [1])\ndef test_b(x): pass")
    assert not has_fast_tests(slow_file) and not has_fast_tests(slow_tests) and has_fast_tests(fast)
    tree = ast.parse('"""Tests of evolve.py."""\nfrom shaper.sim import cpu\n'
                     'from helpers import script_module\nbench = script_module("bench")\n'
                     'ROOT / "scripts" / "plot.py"\nimport view\n'
                     'from run_helpers import evolve_script')
    assert reached(tree, {("run_helpers", "evolve_script"): {"results"}}) == {
        "shaper", "shaper.sim", "shaper.sim.cpu", "scripts/bench.py", "scripts/plot.py",
        "scripts/view.py", "scripts/results.py"}


def test_the_fast_tier_reaches_every_module_and_script():
    every = package_modules() | {f"scripts/{p.name}" for p in (ROOT / "scripts").glob("*.py")}
    reach = fast_tier_reaches()
    assert sorted(every - set(reach)) == [], \
        "not imported by any test file with tests not marked slow"
