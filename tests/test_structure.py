"""The house: the physics package imports nothing above it, and every layout has one definition
(coefficient-row offsets of the kernels, the task's outputs and its observation indices)."""

import ast
import pathlib

import numpy as np
import pytest

import flexlink_gym
from flexlink_gym import FlexLinkEnv
from flexlink_gym.physics import core
from flexlink_gym.task import EP_SIZE, OBS_FEATURES, OUT_SIZE, ObservationLayout, _evaluate_rows

PHYSICS = pathlib.Path(flexlink_gym.__file__).parent / "physics"
ABOVE = ("gymnasium", "torch", "stable_baselines3", "sb3_contrib", "agents", "flexlink_gym")  # absolute imports
FORBIDDEN_SIBLINGS = ("task", "env", "vector_env", "rendering", "studies", "profiles", "lqr")


def _imports(path: pathlib.Path):
    """(module, level) of every import statement in a file, read with ast (nothing is run)."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, 0
        elif isinstance(node, ast.ImportFrom):
            yield node.module or "", node.level
            if node.level >= 1 and node.module is None:  # from . import x, from .. import task
                for alias in node.names:
                    yield alias.name, node.level


def test_physics_imports_nothing_above_it():
    files = sorted(PHYSICS.glob("*.py"))
    assert {f.stem for f in files} >= {"params", "modes", "model", "core", "link", "fem"}
    for f in files:
        for module, level in _imports(f):
            root = module.split(".")[0]
            if level == 0:
                assert root not in ABOVE, f"{f.name} imports {module}"
            else:
                assert level == 1, f"{f.name} imports from {'.' * level}{module}: above the physics package"
                assert root not in FORBIDDEN_SIBLINGS, f"{f.name} imports .{module}"


def test_import_reader_sees_every_form(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import gymnasium\nfrom .. import task\nfrom . import core\nfrom torch.nn import Linear\n"
                 "def g():\n    import stable_baselines3\n")
    assert set(_imports(f)) >= {("gymnasium", 0), ("task", 2), ("core", 1), ("torch.nn", 0), ("stable_baselines3", 0)}


@pytest.mark.parametrize("n", range(1, 9))
def test_kernel_offsets_are_the_layout(n):
    lay = core.layout(n)
    vectors = {"c": core._V_C, "Minv_c": core._V_MINV_C, "gamma": core._V_GAMMA, "tip": core._V_TIP,
               "tip_slope": core._V_SLOPE, "static": core._V_STATIC}
    matrices = {"Minv": core._M_MINV, "M_c": core._M_MC, "K": core._M_K, "C": core._M_C, "M": core._M_M}
    assert set(vectors) == set(core.VECTORS) and set(matrices) == set(core.MATRICES)
    for name, k in vectors.items():
        assert core._vec(k, n) == core._vec.py_func(k, n) == lay[name].start and lay[name].stop - lay[name].start == n
    for name, k in matrices.items():
        assert core._mat(k, n) == core._mat.py_func(k, n) == lay[name].start
        assert lay[name].stop - lay[name].start == n * n
    assert core.row_size(n) == lay["size"].stop == max(s.stop for s in lay.values())
    assert core.n_from_row_size(core.row_size(n)) == n
    if n == 2:  # the scalar two-mode kernel's constants
        assert (core._MIC2, core._GAM2, core._MINV2, core._MC2, core._K2, core._C2) == tuple(
            lay[k].start for k in ("Minv_c", "gamma", "Minv", "M_c", "K", "C"))


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_kernels_read_the_rows_they_are_given(n):
    """Each kernel on rows whose named blocks alone are set: energy and the task's tip read the layout."""
    link = flexlink_gym.FlexibleLink({"n_modes": n})
    x = link.static_state(0.3)
    x[n + 1], x[n + 2:] = 0.7, 0.01
    np.testing.assert_allclose(link.energy(x), _energy_by_name(link, x), rtol=1e-12)
    coef = link.coef
    out = np.zeros((1, OUT_SIZE))
    env = FlexLinkEnv(params={"n_modes": n})
    cfg = env.task.cfg
    _evaluate_rows(x[None].copy(), x[None].copy(), np.zeros(1), coef, np.zeros((1, EP_SIZE)), cfg, np.zeros((1, 2 + 2 * n)),
                   np.zeros((1, env.task.obs_size), np.float32), out)
    from flexlink_gym.task import OUT_SLOPE, OUT_TIP
    lay = core.layout(n)
    assert out[0, OUT_TIP] == pytest.approx(x[1:n + 1] @ coef[0, lay["tip"]], rel=1e-12)
    assert out[0, OUT_SLOPE] == pytest.approx(x[1:n + 1] @ coef[0, lay["tip_slope"]], rel=1e-12)


def _energy_by_name(link, x):
    m, n = link.model, link.n
    a, thd, ad = x[1:n + 1], x[n + 1], x[n + 2:]
    kinetic = 0.5 * (m.J0 + a @ m.M_c @ a) * thd**2 + thd * (m.c @ ad) + 0.5 * ad @ m.M @ ad
    return kinetic + 0.5 * a @ m.K @ a + m.G * np.sin(x[0]) + m.g * np.cos(x[0]) * (m.gamma @ a)


@pytest.mark.parametrize("n", [1, 2, 4])
def test_observation_layout_names_the_env_observation(n):
    env = FlexLinkEnv(params={"n_modes": n})
    obs, info = env.reset(seed=0, options={"theta0": 0.1, "target": 0.4})
    lay = env.task.obs_index
    assert lay == ObservationLayout(n) == ObservationLayout.from_size(obs.size) and lay.size == obs.size
    np.testing.assert_array_equal(obs[lay.state], info["state"].astype(np.float32))
    assert obs[lay.target] == np.float32(0.4) and obs[lay.theta0] == np.float32(0.1) and obs[lay.time] == 0.0
    assert obs[lay.theta] == obs[0] and lay.theta_dot == n + 1
    assert lay.a == slice(1, n + 1) and lay.a_dot == slice(n + 2, 2 + 2 * n)
    # the task features follow the state in OBS_FEATURES order: target, θ0, time, τ_prev
    assert OBS_FEATURES == ("target", "theta0", "time", "previous_torque")
    assert (lay.target, lay.theta0, lay.time, lay.previous_torque) == tuple(range(2 + 2 * n, 6 + 2 * n))
    assert lay.size == 2 * n + 6
    hold = flexlink_gym.FlexibleLink({"n_modes": n}).holding_torque(0.1)
    assert obs[lay.previous_torque] == np.float32(hold)  # at reset: the holding torque at θ0
    obs, *_ = env.step(np.array([5.0], np.float32))
    assert obs[lay.time] == np.float32(env.task.control_dt)
    assert obs[lay.previous_torque] == np.float32(5.0)
    with pytest.raises(ValueError, match="obs has 9 entries"):  # the 2-mode size before τ_prev: no 2+2n+4
        ObservationLayout.from_size(9)
    with pytest.raises(ValueError, match="obs has 6 entries"):
        ObservationLayout.from_size(6)


# --- the agent side -----------------------------------------------------------------------------

ROOT = pathlib.Path(__file__).resolve().parent.parent
AGENTS = ROOT / "agents"


def _agent_modules() -> dict[str, set[str]]:
    """{agents module: the agents modules it imports} (relative and absolute forms, read with ast)."""
    out = {}
    for f in sorted(AGENTS.rglob("*.py")):
        name = ".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        package = name if f.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for module, level in _imports(f):
            if level:
                base = package.rsplit(".", level - 1)[0] if level > 1 else package
                module = f"{base}.{module}" if module else base
            if module.split(".")[0] in ("agents", "train"):
                deps.add(module)
        out[name] = deps
    return out


def test_no_agents_module_imports_the_train_script_or_reads_it_by_path():
    for name, deps in _agent_modules().items():
        assert "train" not in deps, f"{name} imports train.py"
    for f in AGENTS.rglob("*.py"):
        assert "spec_from_file_location" not in f.read_text(), f"{f.name} loads a module by file path"


def test_agents_modules_import_no_cycle():
    graph = _agent_modules()
    known = set(graph)

    def reach(start):
        seen, todo = set(), [start]
        while todo:
            for dep in graph.get(todo.pop(), ()):
                dep = dep if dep in known else dep.rpartition(".")[0]  # from .x import name
                if dep in known and dep not in seen:
                    seen.add(dep)
                    todo.append(dep)
        return seen

    for name in graph:
        assert name not in reach(name), f"{name} imports itself through {sorted(reach(name))}"


def test_a_non_editable_install_runs_the_sweep_and_evaluation_clis_from_elsewhere(tmp_path):
    """pip install . (no deps, no isolation: nothing downloaded) into a folder, then run from another cwd."""
    import subprocess
    import sys

    target, cwd = tmp_path / "site", tmp_path / "elsewhere"
    cwd.mkdir()
    build = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-compile",
                            "-q", "--target", str(target), str(ROOT)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    env = {k: v for k, v in __import__("os").environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(target)
    where = subprocess.run([sys.executable, "-c", "import agents, flexlink_gym; from agents.config import DEFAULT_HYPERPARAMS;"
                            "print(agents.__file__, flexlink_gym.__file__, DEFAULT_HYPERPARAMS.is_file())"],
                           cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert where.returncode == 0, where.stderr
    agents_file, gym_file, has_yml = where.stdout.split()
    assert agents_file.startswith(str(target)) and gym_file.startswith(str(target)) and has_yml == "True"
    for module, usage in (("agents.sweep", "python -m agents.sweep"), ("agents.evaluate", "python -m agents.evaluate"),
                          ("agents.cli", "train.py")):
        run = subprocess.run([sys.executable, "-m", module, "--help"], cwd=cwd, env=env, capture_output=True, text=True,
                             timeout=300)
        assert run.returncode == 0, (module, run.stderr)
        assert run.stdout.startswith(f"usage: {usage}"), run.stdout[:200]
    assert "--timesteps" in run.stdout


def test_the_readme_layout_table_names_every_module_of_the_tree():
    """Every module of flexlink_gym/, flexlink_gym/physics/ and agents/ appears in README.md's Layout table."""
    readme = (ROOT / "README.md").read_text()
    table = readme.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    for folder in ("flexlink_gym", "flexlink_gym/physics", "agents", "agents/evaluate", "agents/sweep"):
        for f in sorted((ROOT / folder).glob("*.py")):
            if f.stem not in ("__init__", "__main__"):
                assert f"`{f.stem}" in table or f"{f.stem}`" in table or f"/{f.name}" in table, \
                    f"{folder}/{f.name} is missing from the README's layout table"
    for path in ("flexlink_gym/physics/core.py", "flexlink_gym/core.py"):
        assert (f"`{path}`" not in readme) or (ROOT / path).is_file(), f"README names {path}, which does not exist"
