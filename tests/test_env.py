"""MJX peg-in-hole model and env API: loading, validation, jit/vmap, stability,
determinism, wrist frames under the largest commands, observation."""

import mujoco
import numpy as np
import pytest
import jax
import jax.numpy as jnp

from softpeg_jax.envs import PegConfig, default_params, make_peg_env, validate_params
from softpeg_jax.envs import model as pm

B, T = 60, 40


@pytest.fixture(scope="module")
def env():
    return make_peg_env(PegConfig())


def test_model_loads_and_is_radian(env):
    m = env.mj_model
    assert (m.nq, m.nv, m.nu, m.npair) == (5, 5, 2, 3)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(m.ngeom)]
    assert names[pm.GEOM_LEFT] == "hole_left" and names[pm.GEOM_PEG] == "peg"
    c = env.config
    np.testing.assert_allclose(m.jnt_range[pm.WRIST_A], [-c.wrist_range_a, c.wrist_range_a])
    assert m.jnt_limited[pm.WRIST_Y] and m.jnt_limited[pm.WRIST_Z] and m.jnt_limited[pm.WRIST_A]
    assert c.substeps == 25 and abs(c.dt - 0.05) < 1e-12


def test_validate_params():
    p = default_params()
    assert validate_params(p) is p
    with pytest.raises(ValueError, match="wrist_stiffness"):
        validate_params(p.replace(wrist_stiffness=jnp.array([-1.0, 1000.0, 0.4])))
    with pytest.raises(ValueError, match="clearance"):
        validate_params(p.replace(clearance=jnp.asarray(-0.001)))
    with pytest.raises(ValueError, match="obs_noise"):
        validate_params(p.replace(obs_noise=jnp.zeros(5)))
    with pytest.raises(ValueError, match="friction"):
        validate_params(p.replace(friction=jnp.asarray(-0.1)))


def test_config_validation():
    with pytest.raises(ValueError, match="solref"):
        PegConfig(timestep=0.0025)  # 20 substeps, but below 2 x the frames' 4 ms solref
    with pytest.raises(ValueError, match="arm_force_limit"):
        PegConfig(arm_force_limit=-1.0)


def test_bad_action_shape_and_primitive(env):
    p = default_params()
    with pytest.raises(ValueError, match="shape"):  # checked before the state is touched
        env.step(None, jnp.zeros(3), p)
    with pytest.raises(ValueError, match="unknown primitive"):
        env.reset_to(jax.random.PRNGKey(0), p, "wiggle")


def _batch_params(n):
    p = default_params()
    r = np.random.default_rng(0)
    bp = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), p)
    k = np.asarray(p.wrist_stiffness) * r.uniform(0.5, 2.0, (n, 3))
    return bp.replace(wrist_stiffness=jnp.asarray(k), clearance=jnp.asarray(r.uniform(5e-4, 2e-3, n)),
                      friction=jnp.asarray(r.uniform(0.2, 1.0, n)), hole_y=jnp.asarray(r.uniform(-3e-3, 3e-3, n)),
                      peg_width=jnp.asarray(r.uniform(0.008, 0.012, n)))


def _schedules(n, lim):
    """(n, T, 2) command sequences, all at the largest magnitude lim."""
    r = np.random.default_rng(1)
    a = np.empty((n, T, 2))
    for i in range(n):
        kind = i % 4
        if kind == 0:  # random bang-bang
            a[i] = lim * np.sign(r.uniform(-1, 1, (T, 2)))
        elif kind == 1:  # push straight down
            a[i] = [0.0, -lim]
        elif kind == 2:  # push down, then sideways
            a[i, : T // 2] = [0.0, -lim]
            a[i, T // 2:] = [lim, -lim]
        else:  # push down and back
            a[i] = [-lim, -lim]
    return jnp.asarray(a)


@pytest.fixture(scope="module")
def rollout(env):
    """One jitted, vmapped call: 60 envs with different params, soft and rigid
    modes, T control steps of the largest commands from the fit start."""

    def one(params, key, actions, mode):
        st = env.set_mode(env.reset_to(key, params, "fit"), mode)

        def body(s, a):
            s = env.step(s, a, params)
            return s, (env.observe(s, params), s.data.qpos)

        s, (obs, qpos) = jax.lax.scan(body, st, actions)
        return obs, qpos, s

    f = jax.jit(jax.vmap(one))
    params = _batch_params(B)
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    acts = _schedules(B, env.config.action_limit)
    modes = jnp.asarray(np.arange(B) % 3 != 2, jnp.int32)  # 2/3 soft, 1/3 rigid
    out1 = f(params, keys, acts, modes)
    out2 = f(params, keys, acts, modes)
    return out1, out2, modes


def test_jit_vmap_shapes(rollout):
    (obs, qpos, st), _, _ = rollout
    assert obs.shape == (B, T, 6) and qpos.shape == (B, T, 5)
    assert np.all(np.asarray(st.step) == T)
    # different params give different trajectories
    assert np.std(np.asarray(obs[:, -1, 0])) > 1e-4


def test_no_nan_and_determinism(rollout):
    (obs, qpos, _), (obs2, qpos2, _), _ = rollout
    assert np.all(np.isfinite(np.asarray(obs))) and np.all(np.isfinite(np.asarray(qpos)))
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(obs2))
    np.testing.assert_array_equal(np.asarray(qpos), np.asarray(qpos2))


def test_wrist_frames_hold_under_largest_commands(env, rollout):
    (_, qpos, _), _, modes = rollout
    c = env.config
    q = np.abs(np.asarray(qpos))
    rng = np.array([c.wrist_range_y, c.wrist_range_z, c.wrist_range_a])
    worst = q[:, :, 2:5].max(axis=(0, 1))
    # frames are soft constraints: allow 5 % overshoot, never more
    assert np.all(worst <= 1.05 * rng), (worst, rng)
    # the largest commands really load the frames (the test is not vacuous)
    assert worst[1] > 0.9 * rng[1]
    # rigid mode keeps the wrist nearly locked under the same commands
    rigid = np.asarray(modes) == 0
    assert q[rigid][:, :, 2:4].max() < 0.3 * rng[1]


def test_observation_noise_and_reference_point(env, rollout):
    (_, _, states), _, _ = rollout
    params = _batch_params(B)
    i = 0
    st = jax.tree_util.tree_map(lambda x: x[i], states)
    p = jax.tree_util.tree_map(lambda x: x[i], params)
    clean = env.observe(st, p)
    np.testing.assert_array_equal(np.asarray(clean), np.asarray(env.tip_state(st, p)))
    pn = p.replace(obs_noise=jnp.full(6, 1e-3))
    noisy = env.observe(st, pn, jax.random.PRNGKey(2))
    d = np.asarray(noisy - clean)
    assert np.all(np.abs(d) > 0) and np.all(np.abs(d) < 6e-3)
    # reference point = MuJoCo's 'tip' site (peg bottom-face centre), y relative
    # to the hole centre and z relative to the surface top (z = 0)
    m = env.mj_model
    d_mj = mujoco.MjData(m)
    d_mj.qpos[:] = np.asarray(st.data.qpos)
    mujoco.mj_kinematics(m, d_mj)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
    tip = d_mj.site_xpos[sid]
    o = np.asarray(clean)
    np.testing.assert_allclose(o[:2], [tip[1] - float(p.hole_y), tip[2]], atol=1e-9)
    np.testing.assert_allclose(o[2], st.data.qpos[pm.WRIST_A])


@pytest.mark.parametrize("kw, match", [
    (dict(arm_force_limit=float("nan")), "arm_force_limit"), (dict(control_hz=float("nan")), "control_hz"),
    (dict(arm_kp=-1.0), "arm_kp"), (dict(solver_iterations=0), "solver_iterations"),
    (dict(gripper_width=-0.01), "gripper_width"), (dict(settle_substeps=-5), "settle_substeps"),
    (dict(timestep=0.0015), "whole number of timesteps"), (dict(rigid_stiffness=(1.0, 1.0, -1.0)), "rigid_stiffness"),
    (dict(start_noise=-1e-3), "start_noise"), (dict(contact_solimp=(0.5, 1.0, 0.001)), "contact_solimp"),
    (dict(contact_solimp=(0.5, 0.8)), "contact_solimp takes 3"), (dict(limit_solimp=(0.9, 0.8, 0.001)), "limit_solimp"),
    (dict(contact_solimp=(0.0, 0.9, 0.001)), "1e-4 <= dmin"),
])
def test_config_rejects_non_finite_negative_and_inexact_periods(kw, match):
    with pytest.raises(ValueError, match=match):
        PegConfig(**kw)


def test_env_functions_check_params_and_mode(env):
    """Every env function goes through apply_params, which checks one parameter
    set: shapes always, values when concrete (before: NaN or negative physics)."""
    p = default_params()
    batched = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (4,) + x.shape), p)
    with pytest.raises(ValueError, match="friction must be finite"):
        env.model(p.replace(friction=jnp.asarray(jnp.nan)), 1)
    with pytest.raises(ValueError, match="wrist_stiffness must be > 0"):
        env.model(p.replace(wrist_stiffness=jnp.array([1000.0, 0.0, 0.4])), 1)
    with pytest.raises(ValueError, match="wrist_damping must be >= 0"):
        env.step(env.place(jnp.zeros(5), 1), jnp.zeros(2), p.replace(wrist_damping=-p.wrist_damping))
    with pytest.raises(ValueError, match="batch shape"):
        env.model(batched, 1)
    with pytest.raises(ValueError, match="different batch shapes.*clearance"):
        validate_params(p.replace(clearance=jnp.ones(3) * 1e-3))
    with pytest.raises(ValueError, match="different batch shapes"):
        validate_params(batched.replace(friction=jnp.ones(3)))
    assert validate_params(batched) is batched
    for mode in (2, -1):
        with pytest.raises(ValueError, match="wrist mode"):
            env.model(p, mode)
        with pytest.raises(ValueError, match="wrist mode"):
            env.set_mode(None, mode)
    st = env.place(jnp.zeros(5), 1)  # observing goes through the same check
    with pytest.raises(ValueError, match="batch shape"):
        env.tip_state(st, batched)
    with pytest.raises(ValueError, match="obs_noise"):
        env.observe(st, p.replace(obs_noise=-jnp.ones(6)), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="hole_y must be finite"):
        env.observe(st, p.replace(hole_y=jnp.asarray(jnp.inf)))
    with pytest.raises(ValueError, match="horizon"):
        env.run_primitive(None, p, "fit", lambda o: jnp.zeros(2), horizon=-3)
    with pytest.raises(ValueError, match="action contains NaN"):
        env.step(env.place(jnp.zeros(5), 1), jnp.array([jnp.nan, 0.0]), p)
    # traced parameters: only the shapes are looked at
    m = jax.jit(lambda q: env.model(q, 1).jnt_stiffness)(p)
    np.testing.assert_allclose(np.asarray(m)[list(pm.WRIST_DOFS)], np.asarray(p.wrist_stiffness))


def test_resting_contacts_settle_at_every_learned_start(env):
    """With the arm holding still at the start of fit, align and insertion (peg
    on the surface; tilted in the slot mouth against the far edge; nearly
    upright in the slot), the contacts settle and the peg comes to rest. With
    MuJoCo's default contact impedance MJX's box-box contact set came and went
    at the align and insertion starts (lost for one substep in ~19, the peg
    kicked to |alpha_dot| ~1.2 rad/s; observed |alpha_dot| at 20 Hz had a median
    of ~0.09 rad/s), while C MuJoCo settled the same states."""
    from softpeg_jax.envs import LEARNED

    p = default_params()
    n = 6
    keys = jax.random.split(jax.random.PRNGKey(3), n * len(LEARNED)).reshape(len(LEARNED), n, 2)
    placed = [jax.vmap(lambda k, nm=nm: env.place_to(k, p, nm))(keys[i]) for i, nm in enumerate(LEARNED)]
    placed = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *placed)

    @jax.jit
    @jax.vmap
    def hold(st):
        st = env.settle(st, p)

        def body(s, _):
            s = env.step(s, jnp.zeros(2), p)
            return s, env.observe(s, p)

        return jax.lax.scan(body, st, None, length=12)[1]

    obs = np.asarray(hold(placed)).reshape(len(LEARNED), n, 12, 6)
    late = np.abs(obs[:, :, 4:, 5])  # alpha_dot after the first 0.2 s
    assert np.all(np.isfinite(obs))
    assert late.max() < 0.03, {nm: late[i].max() for i, nm in enumerate(LEARNED)}
    drift = np.abs(obs[:, :, -1, :3] - obs[:, :, 4, :3]).max(axis=(0, 1))  # 0.25 s -> 0.6 s
    # y within 0.1 mm, alpha 2 mrad; z 0.2 mm: a peg placed high on the far edge at align's start
    # (its tilt and height spread over where learned fits leave it) slides down it while it settles
    # (0.14 mm from 0.25 s to 0.6 s here; creep, not chatter: alpha_dot is at rest above)
    assert drift[0] < 1e-4 and drift[1] < 2e-4 and drift[2] < 2e-3, drift


@pytest.mark.parametrize("script, argv, match", [
    ("contact_probe", ["--command", "0.1"], "--command: expected 2"),
    ("contact_probe", ["--solimp", "0.5,0.8"], "--solimp: expected 3"),
    ("contact_probe", ["--solimp", "0.5,1.2,0.001"], "contact_solimp"),
    ("contact_probe", ["--primitives", "wiggle"], "unknown"), ("contact_probe", ["--starts", "0"], "--starts"),
    ("contact_probe", ["--seconds", "inf"], "--seconds"), ("contact_probe", ["--command", "1,0"], "within"),
    ("contact_probe", ["--command", "nan,0"], "finite"), ("contact_probe", ["--seconds", "1", "--creep-from", "1"], "--creep-from"),
    ("fit_windup", ["--speeds", "50"], "fit's action bound"), ("fit_windup", ["--speeds", "x"], "comma-separated"),
    ("fit_windup", ["--solimp", "0,0.9,0.001"], "contact_solimp"),
    ("insertion_push", ["--lateral", "60"], "command limit"), ("insertion_push", ["--down", "0"], "command limit"),
    ("insertion_push", ["--lateral", "nan"], "finite"), ("insertion_push", ["--starts", "0"], "--starts"),
    ("insertion_push", ["--hz", "-5"], "--hz"), ("insertion_push", ["--down", "x"], "comma-separated"),
])
def test_model_probes_reject_bad_flags(script, argv, match):
    import importlib

    with pytest.raises(SystemExit, match=match):
        importlib.import_module(f"benchmarks.{script}").main(argv)
