"""Gymnasium ecosystem of learner.rl: registered ids (learner/rl/registration.py) and the torch-batched
gymnasium VectorEnv (learner/rl/vector.py) against gymnasium's own SyncVectorEnv of single environments."""
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import torch  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode, SyncVectorEnv  # noqa: E402

import learner.rl  # noqa: E402  (registers the ids)
from examples.vanderpol import VanDerPol  # noqa: E402
from factory.problems import LinearQuadratic, get_problem  # noqa: E402
from learner.rl import BUILTIN_ENVS, ControlEnv, ControlVectorEnv, EnvConfig, register_problem  # noqa: E402

UNSTABLE = dict(A=[[3.0, 0.0], [0.0, 3.0]], B=[[1.0], [0.0]])  # most initial states pass blowup=100 before T


@pytest.mark.parametrize("env_id", [i for i in BUILTIN_ENVS if i != "oclearn/Control-v0"])
def test_registered_ids_make_checked_environments(env_id):
    env = gym.make(env_id)
    assert isinstance(env.unwrapped, ControlEnv) and env.spec.id == env_id
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
        env.reset(seed=0)
        for _ in range(3):
            env.step(env.action_space.sample())  # through gymnasium's passive checker and order enforcer
    assert [str(w.message) for w in caught] == []
    expected = get_problem(BUILTIN_ENVS[env_id]["problem"], domain=BUILTIN_ENVS[env_id].get("domain"))
    assert env.unwrapped.problem.key() == expected.key()


def test_make_options_and_the_generic_id():
    env = gym.make("oclearn/lq-v0", dt=0.25, normalize_obs=True, T=2.0)
    inner = env.unwrapped
    assert inner.config.dt == 0.25 and inner.config.normalize_obs and inner.problem.T == 2.0
    assert inner.control_spec.steps == 8
    env = gym.make("oclearn/Control-v0", problem="examples.vanderpol:VanDerPol", problem_params={"u_max": 0.7},
                   config=EnvConfig(dt=0.2), substeps=2)
    inner = env.unwrapped
    assert inner.problem.key() == VanDerPol(u_max=0.7).key()
    assert (inner.config.dt, inner.config.substeps) == (0.2, 2)
    check_env(inner, skip_render_check=True)
    assert gym.make("oclearn/Control-v0", problem=LinearQuadratic(T=1.5)).unwrapped.problem.T == 1.5
    with pytest.raises(ValueError, match="give the problem"):
        gym.make("oclearn/Control-v0")
    with pytest.raises(ValueError, match="unknown environment option"):
        gym.make("oclearn/lq-v0", dtt=0.1)
    with pytest.raises(ValueError, match="dt must be"):
        gym.make("oclearn/lq-v0", dt=-1.0)


def test_register_problem():
    env_id = register_problem("examples.vanderpol:VanDerPol", problem_params={"u_max": 0.5}, dt=0.2)
    assert env_id == "oclearn/VanDerPol-v0"
    env = gym.make(env_id)
    assert env.unwrapped.problem.key() == VanDerPol(u_max=0.5).key() and env.unwrapped.config.dt == 0.2
    assert gym.make(env_id, dt=0.1).unwrapped.config.dt == 0.1  # make() overrides the registered defaults
    vec = gym.make_vec(env_id, num_envs=3)
    assert isinstance(vec.unwrapped, ControlVectorEnv) and vec.unwrapped.problem.key() == VanDerPol(u_max=0.5).key()
    assert register_problem(LinearQuadratic(T=1.0), "oclearn/lq-short-v0") == "oclearn/lq-short-v0"
    assert gym.make("oclearn/lq-short-v0").unwrapped.problem.T == 1.0
    with pytest.raises(ValueError):
        register_problem("no.such.module:Problem")
    with pytest.raises(ValueError):
        register_problem("lq", "oclearn/bad-v0", substeps=0)


def test_module_prefix_registers_without_an_import():
    """gymnasium.make("learner.rl:oclearn/...") imports learner.rl itself (gymnasium's module:id form)."""
    code = ("import gymnasium as gym\n"
            "env = gym.make('learner.rl:oclearn/lq-v0')\n"
            "vec = gym.make_vec('learner.rl:oclearn/lq-v0', num_envs=2)\n"
            "print(type(env.unwrapped).__name__, type(vec.unwrapped).__name__)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=os.environ.copy(),
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["ControlEnv", "ControlVectorEnv"]


def test_make_vec_gives_the_torch_batched_env():
    vec = gym.make_vec("oclearn/satellite-v0", num_envs=4, dt=0.5)
    assert isinstance(vec, ControlVectorEnv) and vec.num_envs == 4
    assert vec.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert vec.observation_space.shape == (4, 7) and vec.action_space.shape == (4, 3)
    assert vec.single_observation_space == gym.make("oclearn/satellite-v0", dt=0.5).observation_space
    same = gym.make_vec("oclearn/lq-v0", num_envs=2, autoreset_mode="SameStep", dtype="float32")
    assert same.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP and same.loops.x.dtype == torch.float32
    sync = gym.make_vec("oclearn/lq-v0", num_envs=2, vectorization_mode="sync")
    assert isinstance(sync, SyncVectorEnv)
    with pytest.raises(ValueError):
        gym.make_vec("oclearn/lq-v0", num_envs=2, dtype="float16")


def assert_same_infos(a: dict, b: dict, path: str = "infos") -> None:
    """Gymnasium vector infos equal: the same keys, arrays equal to 1e-10 (object arrays per element)."""
    assert sorted(a) == sorted(b), f"{path}: {sorted(a)} != {sorted(b)}"
    for key in a:
        va, vb = a[key], b[key]
        if isinstance(va, dict):
            assert_same_infos(va, vb, f"{path}[{key}]")
        elif va.dtype == object:
            assert [v is None for v in va] == [v is None for v in vb], f"{path}[{key}]"
            for x, y in zip(va, vb):
                if x is not None:
                    np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-10, err_msg=f"{path}[{key}]")
        else:
            assert va.dtype == vb.dtype, f"{path}[{key}]: {va.dtype} != {vb.dtype}"
            np.testing.assert_allclose(va, vb, rtol=1e-10, atol=1e-10, err_msg=f"{path}[{key}]")


@pytest.mark.parametrize("mode", list(AutoresetMode))
@pytest.mark.parametrize("case", ["sat", "unstable"])
def test_vector_env_equals_sync_vector_env_of_single_envs(mode, case):
    """Same seeds, same actions: the torch-batched VectorEnv returns what gymnasium's
    SyncVectorEnv over ControlEnv returns (observations, rewards, flags, infos; 1e-10 in
    float64), in every autoreset mode, over more than two episodes (with divergences for the
    unstable problem)."""
    if case == "sat":
        p, cfg = get_problem("sat"), EnvConfig(dt=0.5)
    else:
        p, cfg = LinearQuadratic(**UNSTABLE), EnvConfig(dt=0.25, blowup=100.0, divergence_penalty=1e5)
    B = 4
    vec = ControlVectorEnv(p, B, cfg, autoreset_mode=mode)
    sync = SyncVectorEnv([lambda: ControlEnv(p, cfg) for _ in range(B)], autoreset_mode=mode)
    assert vec.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"] == mode
    assert vec.observation_space == sync.observation_space and vec.action_space == sync.action_space
    obs, info = vec.reset(seed=5)
    obs_s, info_s = sync.reset(seed=5)
    np.testing.assert_array_equal(obs, obs_s)
    assert_same_infos(info, info_s)
    rng = np.random.default_rng(0)
    ended = 0
    for k in range(3 * vec.control_spec.steps):
        a = rng.uniform(-0.2, 0.2, size=(B, p.m)).astype(np.float32)
        a[0, 0] = 1.5 * (-1) ** k  # beyond the action box: clipped by both
        out, out_s = vec.step(a), sync.step(a)
        for x, y in zip(out[:4], out_s[:4]):
            np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-10)
        assert_same_infos(out[4], out_s[4])
        assert not out[3].any()
        ended += int(out[2].sum())
        if mode == AutoresetMode.DISABLED and out[2].any():
            with pytest.raises(RuntimeError, match="reset_mask"):
                vec.step(a)
            obs, info = vec.reset(options={"reset_mask": out[2].copy()})
            obs_s, info_s = sync.reset(options={"reset_mask": out[2].copy()})
            np.testing.assert_allclose(obs, obs_s, rtol=1e-10, atol=1e-10)
            assert_same_infos(info, info_s)
    assert ended >= 2 * B


def test_vector_env_reset_options_and_seeds():
    p = get_problem("lq")
    vec = ControlVectorEnv(p, 3)
    obs, _ = vec.reset(options={"x0": [0.1, 0.2]})
    np.testing.assert_array_equal(obs[:, 1:], [[0.1, 0.2]] * 3)
    x0 = np.array([[0.1, 0.2], [0.3, -0.4], [0.0, 0.5]])
    obs, _ = vec.reset(options={"x0": x0})
    np.testing.assert_array_equal(obs[:, 1:], x0)
    np.testing.assert_array_equal(vec.states(), x0)
    singles = [ControlEnv(p) for _ in range(3)]
    seeds = [7, 3, 11]
    obs, _ = vec.reset(seed=seeds)
    np.testing.assert_array_equal(obs, [e.reset(seed=s)[0] for e, s in zip(singles, seeds)])
    with pytest.raises(ValueError):
        vec.reset(options={"x0": np.zeros((2, 2))})
    with pytest.raises(ValueError):
        vec.reset(seed=[1, 2])
    with pytest.raises(ValueError):
        vec.reset(options={"reset_mask": np.zeros(3, dtype=bool)})
    with pytest.raises(ValueError):
        ControlVectorEnv(p, 0)


def test_vector_env_float32():
    p = get_problem("sat")
    vec32 = ControlVectorEnv(p, 8, EnvConfig(dt=0.5), dtype=torch.float32)
    vec64 = ControlVectorEnv(p, 8, EnvConfig(dt=0.5))
    o32, _ = vec32.reset(seed=2)
    o64, _ = vec64.reset(seed=2)
    np.testing.assert_allclose(o32, o64, rtol=1e-6, atol=1e-6)
    a = np.random.default_rng(1).uniform(-1, 1, size=(8, 3)).astype(np.float32)
    _, r32, *_ = vec32.step(a)
    _, r64, *_ = vec64.step(a)
    assert r32.dtype == np.float64 and vec32.observation_space.contains(vec32.reset(seed=2)[0])
    np.testing.assert_allclose(r32, r64, rtol=1e-4)


def test_vector_env_device():
    """The states live on the chosen device; an unavailable one is a ValueError."""
    p = get_problem("lq")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            ControlVectorEnv(p, 2, device="cuda")
        pytest.skip("no CUDA device: the GPU run is not checked here")
    gpu, cpu = ControlVectorEnv(p, 16, device="cuda"), ControlVectorEnv(p, 16)
    assert gpu.loops.x.device.type == "cuda"
    np.testing.assert_array_equal(gpu.reset(seed=0)[0], cpu.reset(seed=0)[0])
    a = np.random.default_rng(0).uniform(-1, 1, size=(16, 1))
    for _ in range(gpu.control_spec.steps + 1):
        out, out_c = gpu.step(a), cpu.step(a)
        for x, y in zip(out[:3], out_c[:3]):
            np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-10)
