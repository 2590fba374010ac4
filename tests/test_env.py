"""Reinforcement-learning environments (learner/rl/env.py) and PPO (learner/rl/ppo.py)."""
import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from examples.vanderpol import VanDerPol  # noqa: E402
from factory.problems import LinearQuadratic, get_problem  # noqa: E402
from learner.rl.env import ControlEnv, EnvConfig, control_spec  # noqa: E402
from learner.rl.sb3_env import BatchedControlEnv  # noqa: E402
from learner.evaluation.closed_loop import simulate  # noqa: E402
from learner.rl.ppo import PPOConfig, PPOController, last_path, train_ppo  # noqa: E402


@pytest.mark.parametrize("name", ["sat", "quad", "lq"])
@pytest.mark.parametrize("normalize_obs", [False, True])
def test_check_env(name, normalize_obs):
    env = ControlEnv(get_problem(name), EnvConfig(normalize_obs=normalize_obs))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    assert [str(w.message) for w in caught] == []


def test_check_env_bounded_problem():
    """Control bounds become the action box: a = -1 / +1 are the bounds themselves."""
    p = VanDerPol(u_max=0.7)
    env = ControlEnv(p)
    check_env(env, skip_render_check=True)
    spec = env.control_spec
    np.testing.assert_allclose(spec.control(np.array([[-1.0], [0.0], [1.0], [5.0]]))[:, 0], [-0.7, 0.0, 0.7, 0.7])


def test_unbounded_action_box_is_centred_on_u_d():
    quad = get_problem("quad")
    spec = control_spec(quad, EnvConfig(u_half_width=3.0))
    np.testing.assert_allclose(spec.control(np.zeros((1, 4)))[0], quad.u_d)
    np.testing.assert_allclose(spec.control(np.ones((1, 4)))[0], quad.u_d + 3.0)
    lqr = control_spec(quad, EnvConfig())  # default: 2 x the largest LQR control over the domain box
    assert np.all(lqr.u_half > 0) and np.all(np.isfinite(lqr.u_half))
    np.testing.assert_allclose(control_spec(quad, EnvConfig(lqr_margin=1.0)).u_half, lqr.u_half / 2)


def test_one_sided_bound_cuts_the_action_box():
    inf = np.inf
    quad = get_problem("quad", u_lb=[0.0, -inf, -inf, -inf], u_ub=[inf, inf, inf, 0.5])
    spec = control_spec(quad, EnvConfig(u_half_width=30.0))
    lo, hi = spec.control(-np.ones((1, 4)))[0], spec.control(np.ones((1, 4)))[0]
    np.testing.assert_allclose(lo, [0.0, -30.0, -30.0, -30.0])
    np.testing.assert_allclose(hi, [quad.u_d[0] + 30.0, 30.0, 30.0, 0.5])
    check_env(ControlEnv(quad, EnvConfig(u_half_width=30.0)), skip_render_check=True)


def held_cost(problem, x0, us, times):
    """J of the piecewise-constant control us[k] on [times[k], times[k+1]], by DOP853 at 1e-12."""
    n = problem.n
    y = np.append(x0, 0.0)
    for u, a, b in zip(us, times[:-1], times[1:]):
        def rhs(t, y, u=u):
            x = y[None, :n]
            return np.append(problem.f(x, u[None])[0], problem.L(x, u[None])[0])
        y = solve_ivp(rhs, (a, b), y, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
    return y[n] + problem.M(y[None, :n])[0]


def run_episode(env, actions):
    rewards = []
    for a in actions:
        _, r, terminated, truncated, _ = env.step(a)
        rewards.append(r)
        assert not truncated
        if terminated:
            break
    return np.array(rewards), terminated


@pytest.mark.parametrize("name, dt", [("lq", 0.1), ("sat", 0.25)])
def test_zero_action_return_is_minus_J_of_the_zero_control(name, dt):
    p = get_problem(name)
    env = ControlEnv(p, EnvConfig(dt=dt))
    x0 = p.sample_x0(1, 7)[0]
    env.reset(options={"x0": x0})
    steps = env.control_spec.steps
    rewards, terminated = run_episode(env, [np.zeros(p.m, np.float32)] * steps)
    assert terminated and len(rewards) == steps == round(p.T / dt)
    J = held_cost(p, x0, [p.u_d] * steps, env.control_spec.times)
    assert abs(-rewards.sum() - J) <= 1e-6 * J


def test_held_random_actions_return_on_lq():
    """The hold and the cost quadrature with a non-constant action, and a dt that does not divide T."""
    p = LinearQuadratic(T=2.05)
    env = ControlEnv(p, EnvConfig(dt=0.2, substeps=8))
    spec = env.control_spec
    assert spec.steps == 11 and abs(spec.times[-1] - spec.times[-2] - 0.05) < 1e-12
    x0 = np.array([0.7, -0.3])
    env.reset(options={"x0": x0})
    a = np.random.default_rng(0).uniform(-1, 1, size=(spec.steps, 1))
    rewards, _ = run_episode(env, a)
    J = held_cost(p, x0, spec.control(a), spec.times)
    assert abs(-rewards.sum() - J) <= 1e-6 * J


def test_reset_seeding_and_given_x0():
    p = get_problem("sat")
    env = ControlEnv(p)
    o1, _ = env.reset(seed=11)
    o2, _ = env.reset(seed=11)
    o3, _ = env.reset(seed=12)
    np.testing.assert_array_equal(o1, o2)
    assert not np.array_equal(o1, o3)
    assert o1[0] == 0.0 and np.all(o1[1:] >= p.x0_lb) and np.all(o1[1:] <= p.x0_ub)
    env.reset(seed=11)
    sequence = [env.reset()[0] for _ in range(3)]  # unseeded resets continue the seeded generator
    env.reset(seed=11)
    np.testing.assert_array_equal([env.reset()[0] for _ in range(3)], sequence)
    x0 = np.arange(6) / 10.0
    obs, _ = env.reset(options={"x0": x0})
    np.testing.assert_array_equal(obs[1:], x0)
    np.testing.assert_array_equal(env.state, x0)
    with pytest.raises(ValueError):
        env.reset(options={"x0": [1.0, 2.0]})
    with pytest.raises(ValueError):
        env.reset(options={"x0": [np.nan] * 6})


@pytest.mark.parametrize("name, dt", [("sat", 0.5), ("lq", 0.1)])
def test_batched_equals_single_environments(name, dt):
    """B single environments and one batched environment: same x0 (seeds), same actions, same
    rewards to 1e-10 in float64, over two episodes (the batched one resets itself)."""
    p = get_problem(name)
    B, seed, cfg = 4, 3, EnvConfig(dt=dt)
    batched = BatchedControlEnv(p, B, cfg)
    batched.seed(seed)
    obs = batched.reset()
    singles = [ControlEnv(p, cfg) for _ in range(B)]
    obs_single = np.array([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)])
    np.testing.assert_array_equal(obs, obs_single)
    rng = np.random.default_rng(0)
    N = batched.control_spec.steps
    returns, returns_single = np.zeros((2, B)), np.zeros((2, B))
    for episode in range(2):
        for k in range(N):
            a = rng.uniform(-0.2, 0.2, size=(B, p.m))
            a[0, 0] = 1.5 * (-1) ** k  # beyond the action box: clipped by both
            obs, r, done, infos = batched.step(a)
            returns[episode] += r
            for i, e in enumerate(singles):
                o, ri, term, _, info = e.step(a[i])
                returns_single[episode, i] += ri
                assert term == done[i] == (k == N - 1)
                if term:
                    np.testing.assert_allclose(infos[i]["terminal_observation"], o, rtol=1e-10, atol=1e-10)
                    assert abs(infos[i]["J"] - info["J"]) <= 1e-10 * info["J"]
                    o, _ = e.reset()  # as the batched env did: the same generator continues
                np.testing.assert_allclose(obs[i], o, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(returns, returns_single, rtol=1e-10, atol=0)
    assert np.all(returns < 0)


def test_batched_reset_options():
    p = get_problem("lq")
    env = BatchedControlEnv(p, 3)
    env.set_options([{"x0": [0.1, 0.2]}, {}, {"x0": [-0.3, 0.4]}])
    obs = env.reset()
    np.testing.assert_array_equal(obs[[0, 2], 1:], [[0.1, 0.2], [-0.3, 0.4]])
    np.testing.assert_array_equal(env.states(), obs[:, 1:])
    assert obs.shape == (3, 3) and env.observation_space.contains(obs[1])
    with pytest.raises(ValueError):
        BatchedControlEnv(p, 0)


def test_divergence_guard():
    """An unstable loop beyond `blowup` ends with the penalty, in both environments; obs stays in its space."""
    p = LinearQuadratic(A=[[3.0, 0.0], [0.0, 3.0]], B=[[1.0], [0.0]])
    cfg = EnvConfig(blowup=100.0, divergence_penalty=1e5)
    env = ControlEnv(p, cfg)
    env.reset(options={"x0": [1.0, 1.0]})
    rewards, terminated = run_episode(env, [np.zeros(1, np.float32)] * env.control_spec.steps)
    assert terminated and rewards[-1] == -1e5 and len(rewards) < env.control_spec.steps  # e^{3t} > 100 at t = 1.54 s
    assert np.all(rewards[:-1] > -1e4)
    batched = BatchedControlEnv(p, 2, cfg)
    batched.set_options([{"x0": [1.0, 1.0]}, {"x0": [0.0, 0.0]}])
    batched.reset()
    for k in range(len(rewards)):
        obs, r, done, infos = batched.step(np.zeros((2, 1)))
        assert batched.observation_space.contains(obs[0])
    np.testing.assert_array_equal(done, [True, False])
    assert infos[0]["diverged"] and r[0] == -1e5 and r[1] == 0.0
    assert np.isfinite(infos[0]["terminal_observation"]).all()
    with pytest.raises(ValueError):
        env.reset(options={"x0": [1e3, 0.0]})


def test_config_validation():
    for bad in (dict(dt=0.0), dict(substeps=0), dict(u_half_width=-1.0), dict(blowup=np.inf)):
        with pytest.raises(ValueError):
            EnvConfig(**bad).validate()
    for bad in (dict(batch_size=100), dict(gae_lambda=1.5), dict(n_envs=0), dict(activation="nope"),
                dict(env_dtype="float16"), dict(env=EnvConfig(dt=-1.0))):
        with pytest.raises(ValueError):
            PPOConfig(**bad).validate()
    cfg = PPOConfig()
    assert cfg.gae_lambda == 0.98 and cfg.n_epochs == 1 and cfg.validate() is cfg
    assert cfg.sb3_kwargs()["policy_kwargs"]["net_arch"] == {"pi": [64] * 3, "vf": [64] * 3}


TINY = dict(total_timesteps=512, n_envs=8, n_steps=32, batch_size=64, checkpoint_every=256)


def test_tiny_ppo_trains_saves_loads_and_controls(tmp_path):
    p = get_problem("lq")
    out = str(tmp_path / "ppo_lq.zip")
    assert train_ppo(p, PPOConfig(**TINY), out, verbosity=0) == out
    c = PPOController(out, p)
    assert c.model.num_timesteps == 512 and c.model.policy.device.type == "cpu"
    x = np.random.default_rng(0).uniform(-3, 3, size=(7, 2))
    u = c(np.linspace(0, p.T, 7), x)
    assert u.shape == (7, 1) and np.all(np.isfinite(u))
    box = c.spec.u_center + c.spec.u_half * np.array([-1.0, 1.0])
    assert np.all((u >= box[0]) & (u <= box[1]))
    assert c(0.0, x[0]).shape == (1,)
    np.testing.assert_array_equal(c(1.0, x), c(np.full(7, 1.0), x))  # deterministic, t scalar or (B,)
    J, _ = simulate(p, c, x[:3])  # the same closed-loop evaluator as every controller
    assert np.all(np.isfinite(J)) and np.all(J > 0)
    with pytest.raises(ValueError, match="trained on"):
        PPOController(out, LinearQuadratic(T=2.0))
    with pytest.raises(ValueError):
        PPOController(str(tmp_path / "missing.zip"), p)
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError):
        PPOController(str(tmp_path / "junk.zip"), p)


def test_ppo_device(tmp_path):
    """PPO trains on the chosen torch device (learner.model.device.resolve_device); an unavailable
    device is a ValueError before anything is written."""
    import torch

    p = get_problem("lq")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            train_ppo(p, PPOConfig(**TINY), str(tmp_path / "gpu.zip"), verbosity=0, device="cuda")
        assert list(tmp_path.iterdir()) == []
        with pytest.raises(ValueError, match="unknown device"):
            train_ppo(p, PPOConfig(**TINY), str(tmp_path / "x.zip"), verbosity=0, device="abacus")
        pytest.skip("no CUDA device: the GPU run is not checked here")
    out = str(tmp_path / "gpu.zip")
    train_ppo(p, PPOConfig(**TINY), out, verbosity=0, device="cuda")
    c = PPOController(out, p, device="cuda")
    assert c.model.policy.device.type == "cuda"
    x = np.random.default_rng(0).uniform(-3, 3, size=(5, 2))
    np.testing.assert_allclose(c(0.5, x), PPOController(out, p)(0.5, x), rtol=1e-5, atol=1e-6)
    train_ppo(p, PPOConfig(**{**TINY, "total_timesteps": 1024}), out, resume=True, verbosity=0, device="cuda")
    assert PPOController(out, p).model.num_timesteps == 1024


def test_ppo_controller_saturates_to_bounds(tmp_path):
    p = VanDerPol(u_max=0.5)
    out = str(tmp_path / "vdp.zip")
    train_ppo(p, PPOConfig(**TINY), out, verbosity=0)
    c = PPOController(out, p)
    u = c(0.0, np.random.default_rng(1).uniform(-50, 50, size=(64, 2)))
    assert np.all(np.abs(u) <= 0.5) and np.all(np.isfinite(u))


def test_ppo_resume(tmp_path, monkeypatch):
    import tempfile

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))  # where SB3's default logger makes its folders
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    p = get_problem("lq")
    out = str(tmp_path / "ppo.zip")
    train_ppo(p, PPOConfig(**TINY), out, verbosity=0)
    assert last_path(out) == str(tmp_path / "ppo.last.zip")
    train_ppo(p, PPOConfig(**{**TINY, "total_timesteps": 1024}), out, resume=True, verbosity=0)
    assert PPOController(out, p).model.num_timesteps == 1024
    assert list(tmp.glob("SB3-*")) == []  # no log folder left behind, fresh or resumed (torch may cache there)
    with pytest.raises(ValueError, match="other settings"):
        train_ppo(p, PPOConfig(**{**TINY, "learning_rate": 1e-3}), out, resume=True, verbosity=0)
    with pytest.raises(ValueError):
        train_ppo(p, PPOConfig(**TINY), str(tmp_path / "no" / "dir.zip"), verbosity=0)


def test_ppo_keeps_the_best_validating_model(tmp_path, monkeypatch):
    """With eval_every, OUT is the model of the best validation (mean closed-loop J of the
    deterministic policy on fixed states), not the last; the history goes to OUT's .csv and the
    model's metadata, and survives a resume."""
    import learner.rl.ppo as ppo

    p = get_problem("lq")
    out = str(tmp_path / "ppo.zip")
    scores = iter([5.0, 2.0, 7.0, 3.0, 1.0])  # validations at 256, 512, 768 (end), then 1024 and 1280
    monkeypatch.setattr(ppo._Validation, "__call__", lambda self, model: next(scores))
    cfg = PPOConfig(**{**TINY, "total_timesteps": 768, "eval_every": 256})
    train_ppo(p, cfg, out, verbosity=0)
    best = PPOController(out, p)
    assert best.model.num_timesteps == 512  # the best score, not the last model (768)
    assert PPOController(last_path(out), p).model.num_timesteps == 768
    val = best.meta["validation"]
    assert val["best"] == 2.0 and val["best_steps"] == 512
    rows = (tmp_path / "ppo.csv").read_text().splitlines()
    assert rows[0] == "steps,val_mean_J,train_J" and [r.split(",")[:2] for r in rows[1:]] == [
        ["256", "5"], ["512", "2"], ["768", "7"]]
    train_ppo(p, PPOConfig(**{**TINY, "total_timesteps": 1280, "eval_every": 256}), out, resume=True, verbosity=0)
    assert PPOController(out, p).model.num_timesteps == 1280  # 1.0 beats the resumed best 2.0
    assert len((tmp_path / "ppo.csv").read_text().splitlines()) == 1 + 5
    monkeypatch.undo()
    J = ppo._Validation(p, PPOConfig(eval_states=4))(PPOController(out, p).model)  # the real score
    assert np.isfinite(J) and J > 0
    for bad in (dict(eval_every=-1), dict(eval_states=0), dict(eval_rtol=0.0)):
        with pytest.raises(ValueError):
            PPOConfig(**bad).validate()


@pytest.mark.parametrize("sig", [None, "SIGTERM"])
def test_ppo_interrupt_saves_and_resumes(tmp_path, monkeypatch, sig):
    """Ctrl-C (or SIGTERM) during training: OUT.last.zip is saved, OUT is not written, resume
    finishes the run."""
    import os
    import signal

    import learner.rl.ppo as ppo

    p = get_problem("lq")
    out = str(tmp_path / "ppo.zip")
    step = ppo._Report._on_step

    def interrupted(self):
        if self.num_timesteps >= 256:
            if sig is None:
                raise KeyboardInterrupt
            os.kill(os.getpid(), getattr(signal, sig))
        return step(self)

    monkeypatch.setattr(ppo._Report, "_on_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_ppo(p, PPOConfig(**{**TINY, "checkpoint_every": 10_000}), out, verbosity=0)
    monkeypatch.setattr(ppo._Report, "_on_step", step)
    assert not (tmp_path / "ppo.zip").exists()
    assert PPOController(last_path(out), p).model.num_timesteps == 256
    train_ppo(p, PPOConfig(**{**TINY, "checkpoint_every": 10_000}), out, resume=True, verbosity=0)
    assert PPOController(out, p).model.num_timesteps == 512


def test_cli_ppo_then_evaluate_the_model(tmp_path):
    """`oclearn ppo` trains and saves a model; `oclearn evaluate --policy MODEL.zip` evaluates it
    with the same closed-loop evaluator as every controller; bad settings are one line, exit 2."""
    from typer.testing import CliRunner

    from cli import factory_app, learn_app

    r = CliRunner().invoke(learn_app, ["ppo", "-p", "lq", "--timesteps", "256", "--envs", "8",
                                       "--out", str(tmp_path / "m.zip")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "m.zip").exists()
    r = CliRunner().invoke(factory_app, ["generate", "-p", "lq", "--n", "3", "--points", "11",
                                         "--out", str(tmp_path / "v.h5"), "-q"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(learn_app, ["evaluate", "--policy", str(tmp_path / "m.zip"), "--label", "ppo",
                                       "--data", str(tmp_path / "v.h5"), "--rtol", "1e-6",
                                       "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    assert "| ppo |" in (tmp_path / "rep" / "report.md").read_text()
    r = CliRunner().invoke(learn_app, ["ppo", "-p", "lq", "--dt", "0", "--out", str(tmp_path / "x.zip")])
    assert r.exit_code == 2 and "error: dt must be" in r.output and not (tmp_path / "x.zip").exists()
