"""The import layers (README "Layout"): a module imports only from its own layer or below,
and the simulation core loads neither torch nor zenoh (nor anything above it).

Every `import` statement of every module counts, the ones inside functions too: a lazy
import is still a dependency. Only imports under `if TYPE_CHECKING:` (annotations, never
run) are left out. A module's layer is that of the longest prefix of its name
in LAYERS, so a new file lands in its package's layer unless it is listed.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("intent_proto", "belief_service", "agent_node", "trainer", "launcher")

WIRE, WORLD, AGENT, PLANNERS, TRANSPORT, PROCESSES, LEARNING, LAUNCHER = range(8)
LAYERS = {
    "intent_proto": WIRE,  # messages, codec, keys
    "belief_service.core": WORLD,  # the simulation core: scenario, field, GP, metric, records
    "agent_node.core": AGENT,  # intent, the planner interface, fusion, the in-process engine
    "agent_node.planners": PLANNERS,  # the planners
    "agent_node.policy": PLANNERS,  # the learned policy (torch) and what it sees
    "belief_service.transport": TRANSPORT,  # the bus: streams, zenoh, auth, supervision
    "belief_service": PROCESSES,  # the world and monitor processes
    "agent_node": PROCESSES,  # the agent process
    "trainer": LEARNING,
    "launcher": LAUNCHER,
}
CORE = ["belief_service.core", "agent_node.core"]  # the packages; core_modules() their files


def layer(module: str) -> int:
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in LAYERS:
            return LAYERS[".".join(parts[:n])]
    raise KeyError(module)


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def is_module(name: str) -> bool:
    p = ROOT.joinpath(*name.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every project module `path` imports."""
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    return imports_in(path.read_text(), package)


def imports_in(source: str, package: str) -> list[tuple[int, str]]:
    tree = ast.parse(source)
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
                   and ast.unparse(block.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")
                   for stmt in block.body for n in ast.walk(stmt)}
    found = []
    for node in ast.walk(tree):
        if id(node) in typing_only:  # annotations only: never imported at run time
            continue
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from .x import y
                up = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join([*up, *([base] if base else [])])
            for a in node.names:  # `from pkg import module` imports the module
                sub = f"{base}.{a.name}"
                found.append((node.lineno, sub if is_module(sub) else base))
    return [(line, m) for line, m in found if m.split(".")[0] in PACKAGES]


def core_modules() -> list[str]:
    """Every module of the core packages (CORE), the packages included."""
    return [m for m in map(module_name, all_modules())
            if any(m == c or m.startswith(c + ".") for c in CORE)]


def all_modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_every_module_has_a_layer():
    for path in all_modules():
        layer(module_name(path))


def test_imports_follow_the_layer_order():
    wrong = []
    for path in all_modules():
        me = module_name(path)
        for line, target in imports(path):
            if layer(target) > layer(me):
                wrong.append(f"{path.relative_to(ROOT)}:{line} ({me}, layer {layer(me)}) "
                             f"imports {target} (layer {layer(target)})")
    assert not wrong, "imports against the layer order:\n" + "\n".join(wrong)


def test_the_checker_sees_a_wrong_import():
    """The check can fail: an upward import, lazy inside a function, is found."""
    source = (ROOT / "belief_service" / "core" / "gp.py").read_text()
    source += "\n\ndef f():\n    from launcher.benches.bench import run_one\n"
    found = [m for _, m in imports_in(source, "belief_service")]
    assert "launcher.benches.bench" in found
    assert layer("launcher.benches.bench") > layer("belief_service.core.gp")


def test_packages_form_no_cycle():
    """Package to package, the imports point one way (belief_service never imports
    agent_node: the monitor does not load the planner interface)."""
    edges = {pkg: set() for pkg in PACKAGES}
    for path in all_modules():
        me = module_name(path).split(".")[0]
        edges[me] |= {m.split(".")[0] for _, m in imports(path)} - {me}

    def reaches(a, b, seen=()):
        return any(n == b or (n not in seen and reaches(n, b, (*seen, n))) for n in edges[a])

    cycles = sorted(p for p in PACKAGES if reaches(p, p))
    assert not cycles, {p: sorted(edges[p]) for p in cycles}


@pytest.mark.parametrize("banned", [("torch", "zenoh")])
def test_core_loads_no_torch_no_zenoh_nothing_above(banned):
    """Importing the whole core loads neither torch nor zenoh, and of the project only the
    core (and the packages holding it, whose __init__ imports nothing at load)."""
    core = core_modules()
    allowed = set(core) | {"agent_node", "belief_service"}
    code = ("import importlib, sys\n"
            f"for m in {core!r}: importlib.import_module(m)\n"
            f"bad = [m for m in sys.modules if m.split('.')[0] in {banned!r}]\n"
            "assert not bad, bad\n"
            f"ours = [m for m in sys.modules if m.split('.')[0] in {PACKAGES!r}]\n"
            f"above = sorted(set(ours) - {allowed!r})\n"
            "assert not above, above\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_planners_and_learning_load_no_zenoh():
    """The planners, the policy and the in-process learning never load the bus."""
    mods = ["agent_node.planners", "agent_node.planners.rigtree", "agent_node.planners.greedy",
            "agent_node.planners.random", "agent_node.planners.diffusion",
            "agent_node.policy.observation", "agent_node.policy", "trainer.bc", "trainer.dppo.core",
            "trainer.expert_data", "launcher.benches.bench"]
    code = ("import importlib, sys\n"
            f"for m in {mods!r}: importlib.import_module(m)\n"
            "bad = [m for m in sys.modules if m.split('.')[0] == 'zenoh']\n"
            "assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_an_agent_without_a_learned_planner_loads_no_torch():
    """A `greedy` or `rigtree` agent process never loads torch (~100 MB a process, which a
    50-agent team pays 50 times): the node, the spec check (options included) and the
    builtin planners stay torch-free; a learned planner loads it."""
    code = ("import sys\n"
            "from agent_node.node import AgentNode\n"
            "from agent_node.planners import make_planner, parse_spec\n"
            "parse_spec('aid@candidates=8,virtual=mean')\n"
            "for name in ('greedy', 'rigtree', 'rigtree-pm', 'random'): make_planner(name)\n"
            "assert 'torch' not in sys.modules, 'torch loaded'\n"
            "make_planner('diffusion')\n"
            "assert 'torch' in sys.modules\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
