"""The kernels without the product's heavy dependencies; precision warning; error messages."""

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.gp import make_gp_model, predict_moments
from softpeg_jax.pilco import rollout
from softpeg_jax.policy import PolicySpec, init_policy

HEAVY = ["mujoco", "mujoco.mjx", "brax", "brax.envs", "flax", "flax.struct", "orbax", "orbax.checkpoint",
         "roslibpy", "matplotlib", "scipy", "websockets"]


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300)


def test_kernels_import_with_the_heavy_modules_blocked():
    out = _run(f"""
        import sys
        for name in {HEAVY!r}:
            sys.modules[name] = None  # any import of them raises ImportError
        import softpeg_jax, softpeg_jax.gp, softpeg_jax.policy, softpeg_jax.reward, softpeg_jax.pilco
        from softpeg_jax.pilco import make_learner, LearnerConfig
        from softpeg_jax.gp import TrigInputs, trig_moments
        make_learner(LearnerConfig(state_dim=2, action_dim=1, horizon=3, max_rollouts=2))
        product = [m for m in sys.modules if m.split(".")[:2] in (
            ["softpeg_jax", "envs"], ["softpeg_jax", "sweep"], ["softpeg_jax", "robot"], ["softpeg_jax", "trainer"])]
        assert not product, product
        print("ok")
    """)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


KERNEL_PACKAGES = ("gp", "policy", "pilco")
PRODUCT = ("softpeg_jax.envs", "softpeg_jax.sweep", "softpeg_jax.robot", "softpeg_jax.trainer",
           "softpeg_jax.deploy", "softpeg_jax.checkpoint")


def _imported_modules(path):
    """Absolute names of every module a source file imports, relative imports resolved."""
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]  # e.g. ("softpeg_jax", "gp")
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else ()
            module = ".".join((*base, node.module) if node.module else base)
            names.append(module)
            names += [f"{module}.{a.name}" for a in node.names]
    return names


ROOT = Path(__file__).resolve().parents[1]


def test_kernel_sources_import_nothing_of_the_product():
    sources = [ROOT / "softpeg_jax" / "reward.py"]
    for package in KERNEL_PACKAGES:
        sources += sorted((ROOT / "softpeg_jax" / package).glob("*.py"))
    assert len(sources) > 10
    # the scanner sees relative and absolute imports (the trainer's own do name the product)
    assert "softpeg_jax.envs" in _imported_modules(ROOT / "softpeg_jax" / "trainer" / "train.py")
    assert "softpeg_jax.gp.fit.GPFitConfig" in _imported_modules(ROOT / "softpeg_jax" / "pilco" / "data.py")
    for path in sources:
        for name in _imported_modules(path):
            assert not name.startswith(PRODUCT), f"{path.relative_to(ROOT)} imports {name}"
            assert name.split(".")[0] not in {h.split(".")[0] for h in HEAVY}, f"{path.relative_to(ROOT)} imports {name}"


def test_float32_warns_once():
    out = _run("""
        import warnings
        import jax.numpy as jnp
        from softpeg_jax.gp import gp_moments, make_gp_model, trig_moments
        X = jnp.ones((4, 2), jnp.float32) * jnp.arange(4.0, dtype=jnp.float32)[:, None]
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            model = make_gp_model(X, X[:, :1], jnp.ones(4, bool), jnp.ones((1, 2)), jnp.ones(1), jnp.ones(1) * 0.1)
            gp_moments(model, jnp.zeros(2), jnp.eye(2) * 0.1)
            trig_moments(jnp.zeros(2), jnp.eye(2) * 0.1, (1,))
        msgs = [str(x.message) for x in w if "jax_enable_x64" in str(x.message)]
        print(len(msgs)); print(msgs[0])
    """)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert lines[0] == "1" and "float32" in lines[1] and "gp_moments" in lines[1]


def test_predict_moments_without_the_mask_says_so():
    X, Y = jnp.ones((3, 2)), jnp.ones((3, 1))
    with pytest.raises(TypeError, match="mask"):
        predict_moments(X, Y, jnp.ones((1, 2)), jnp.ones(1), jnp.ones(1), jnp.zeros(2), jnp.eye(2))


def test_input_width_error_says_the_gp_inputs_are_state_and_action():
    X = np.random.default_rng(0).normal(size=(5, 2))  # [x] only, the action is missing
    model = make_gp_model(X, X, np.ones(5, bool), np.ones((2, 2)), np.ones(2), np.full(2, 0.1))
    spec = PolicySpec(state_dim=2, n_basis=3)
    params = init_policy(jnp.zeros(2, jnp.uint32), spec, jnp.zeros(2), jnp.eye(2))
    with pytest.raises(ValueError, match=r"gp_model.X must have shape \(N, 3\).*\[state x \(D=2\), action u \(F=1\)\]"):
        rollout(model, spec, params, jnp.zeros(2), jnp.eye(2), 3, jnp.zeros(2), jnp.ones(2))


def test_trainer_exports_resolve_and_the_trained_policy_needs_no_mjx():
    out = _run(f"""
        import sys
        for name in {HEAVY!r}:
            sys.modules[name] = None
        from softpeg_jax.trainer import TrainedPolicy, policy_template, trained_controller
        assert "softpeg_jax.envs" not in sys.modules
        print("ok")
    """)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
    import softpeg_jax.trainer as trainer

    missing = [name for name in trainer.__all__ if not hasattr(trainer, name)]
    assert not missing, missing
    with pytest.raises(AttributeError, match="no_such_name"):
        trainer.no_such_name
