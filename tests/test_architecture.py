"""The package's layering (docs/architecture.md): the agent side runs without the simulator, and modules use
each other's public names only."""

import ast
import os
import pathlib
import subprocess
import sys

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "msmem_jax"

#: What a real robot's planner imports: belief, information gain, grasp and push reasoning, the robot's
#: geometry, the planner's decision pieces and the networks.
AGENT_MODULES = ("msmem_jax", "msmem_jax.belief", "msmem_jax.info_gain", "msmem_jax.evidential", "msmem_jax.geometry",
                 "msmem_jax.io",
                 "msmem_jax.robot", "msmem_jax.grasp", "msmem_jax.push", "msmem_jax.planner",
                 "msmem_jax.planner.mmas", "msmem_jax.planner.ugs", "msmem_jax.planner.predictors", "msmem_jax.models",
                 "msmem_jax.train",
                 "msmem_jax.testing.synthetic")
SIMULATOR_LIBRARIES = ("mujoco", "trimesh")
WORLD_SIDE = ("msmem_jax.sim", "msmem_jax.data", "msmem_jax.eval", "msmem_jax.configs")


def test_agent_side_imports_without_the_simulator():
  code = ("import importlib, sys\n"
          f"for m in {AGENT_MODULES!r}:\n"
          "  importlib.import_module(m)\n"
          f"print(' '.join(sorted(k for k in {SIMULATOR_LIBRARIES!r} if k in sys.modules)))\n"
          "print(' '.join(sorted(k for k in sys.modules if k.startswith('msmem_jax.sim'))))\n")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                       env=dict(os.environ, JAX_PLATFORMS="cpu")).stdout.splitlines()
  assert out[0] == "", f"the agent side loaded {out[0]}"
  assert out[1] == "", f"the agent side loaded simulator modules: {out[1]}"


def _modules():
  for path in sorted(PACKAGE.rglob("*.py")):
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    yield ".".join(parts), path


def _is_module(package: str, name: str) -> bool:
  base = PACKAGE.parent.joinpath(*package.split("."), name)
  return base.with_suffix(".py").exists() or (base / "__init__.py").exists()


def test_no_private_names_cross_modules():
  """``from msmem_jax.x import _name`` and ``alias._name`` on an imported msmem_jax module are refused
  (package-internal helper modules such as ``msmem_jax._linalg`` are shared on purpose and allowed)."""
  offences = []
  for name, path in _modules():
    tree = ast.parse(path.read_text(), str(path))
    aliases = set()
    for node in ast.walk(tree):
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("msmem_jax"):
        for a in node.names:
          if a.name.startswith("_") and not a.name.startswith("__") and not _is_module(node.module, a.name):
            offences.append(f"{name}: from {node.module} import {a.name}")
          else:
            aliases.add(a.asname or a.name)
      elif isinstance(node, ast.Import):
        aliases.update(a.asname or a.name for a in node.names if a.name.startswith("msmem_jax"))
    for node in ast.walk(tree):
      if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
          and node.attr.startswith("_") and not node.attr.startswith("__")):
        offences.append(f"{name}:{node.lineno}: {node.value.id}.{node.attr}")
  assert not offences, "private names used across modules:\n" + "\n".join(offences)


@pytest.mark.parametrize("layer", ["robot", "grasp", "push", "models", "train", "planner", "belief", "info_gain",
                                   "geometry", "io"])
def test_agent_packages_never_import_the_simulator(layer):
  """Statically, at any depth (function-level imports too): agent packages name no ``msmem_jax.sim``,
  ``msmem_jax.data``, ``msmem_jax.eval``, ``msmem_jax.configs``, mujoco or trimesh import."""
  roots = [p for p in (PACKAGE / layer, PACKAGE / f"{layer}.py") if p.exists()]
  files = [f for r in roots for f in ([r] if r.is_file() else sorted(r.rglob("*.py")))]
  assert files
  bad = []
  for f in files:
    for node in ast.walk(ast.parse(f.read_text(), str(f))):
      mods = [node.module or ""] if isinstance(node, ast.ImportFrom) else (
          [a.name for a in node.names] if isinstance(node, ast.Import) else [])
      for m in mods:
        if m.split(".")[0] in SIMULATOR_LIBRARIES or m.startswith(WORLD_SIDE):
          bad.append(f"{f.relative_to(PACKAGE)}:{node.lineno}: {m}")
  assert not bad, "\n".join(bad)


def _import_graph() -> dict[str, set[str]]:
  """Module → the msmem_jax modules it imports anywhere in its body (function-level imports included)."""
  mods = dict(_modules())

  def resolve(module, name=None):
    if name and f"{module}.{name}" in mods:
      return f"{module}.{name}"
    return module if module in mods else None

  graph = {}
  for name, path in mods.items():
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("msmem_jax"):
        out.update(t for t in (resolve(node.module, a.name) for a in node.names) if t)
      elif isinstance(node, ast.Import):
        out.update(a.name for a in node.names if a.name in mods)
    out.discard(name)
    graph[name] = out
  return graph


def test_no_import_cycles():
  """No two modules import each other, directly or through others (Tarjan's strongly connected components)."""
  graph = _import_graph()
  index, low, stack, on_stack, cycles = {}, {}, [], set(), []

  def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on_stack.add(v)
    for w in graph[v]:
      if w not in index:
        visit(w)
        low[v] = min(low[v], low[w])
      elif w in on_stack:
        low[v] = min(low[v], index[w])
    if low[v] == index[v]:
      comp = []
      while True:
        w = stack.pop()
        on_stack.discard(w)
        comp.append(w)
        if w == v:
          break
      if len(comp) > 1:
        cycles.append(sorted(comp))

  for v in sorted(graph):
    if v not in index:
      visit(v)
  assert len(graph) > 50 and any(graph.values())  # the graph was really read
  assert not cycles, f"import cycles: {cycles}"
