"""The Gymnasium and VecEnv wrappers against the real server (gRPC and Zenoh)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import grl_client as g
from grl_client import envs, rl, spec

import reference_geometry as geo

CENTER = np.array([0.5, 0.5, 0.5, 0.5])


class ProductEnv(gym.Env):
    """Action S³ × SPD(3) × R²; observation (quaternion, SPD matrix, R² vector) on manifolds."""

    action_manifolds = [spec.Sphere3(), spec.Spd(3), spec.Euclidean(2)]
    observation_manifolds = [spec.Sphere3(), spec.Spd(3), spec.Euclidean(2)]

    def __init__(self):
        self.observation_space = gym.spaces.Tuple(
            [gym.spaces.Box(-1, 1, (4,)), gym.spaces.Box(-np.inf, np.inf, (3, 3)), gym.spaces.Box(-np.inf, np.inf, (2,))]
        )
        self.action_space = gym.spaces.Tuple(
            [gym.spaces.Box(-1, 1, (4,)), gym.spaces.Box(-np.inf, np.inf, (3, 3)), gym.spaces.Box(-np.inf, np.inf, (2,))]
        )
        self.received = []
        self.t = 0

    def _obs(self):
        rng = self.np_random
        return (envs.random_quaternion(rng) * rng.choice([-1, 1]), envs.random_spd(rng), rng.standard_normal(2))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.last_obs = self._obs()
        return self.last_obs, {"reference": (CENTER, np.eye(3), np.zeros(2))}

    def step(self, action):
        self.received.append(action)
        self.t += 1
        self.last_obs = self._obs()
        return self.last_obs, 0.0, self.t >= 3, False, {"reference": (CENTER, 2 * np.eye(3), np.ones(2))}


@pytest.mark.parametrize(
    "env_fn,param,dim",
    [
        (envs.WahbaQuatEnv, "grl", 3),
        (envs.WahbaQuatEnv, "gpp", 4),
        (envs.WahbaQuatEnv, "bpp", 4),
        (envs.WahbaSpdEnv, "grl", 6),
        (envs.WahbaSpdEnv, "cholesky", 6),
        (envs.WahbaSpdEnv, "mandel", 6),
        (ProductEnv, "grl", 3 + 6 + 2),
    ],
)
def test_action_space_is_the_intrinsic_dimension(grpc_client, env_fn, param, dim):
    w = rl.GrlActionWrapper(env_fn(), grpc_client, param)
    assert w.action_space.shape == (dim,)
    assert grpc_client.get_session(w.session_id).action_dim == dim
    w.close()


@pytest.mark.parametrize("param", ["grl", "gpp", "bpp"])
def test_quat_wrapper_actions_equal_the_servers_mapping(client, param):
    env = rl.GrlActionWrapper(envs.WahbaQuatEnv(n_vectors=5), client, param, bases=[CENTER], report="sync")
    name = "gpp" if param == "bpp" else param
    direct = client.create_session(spec.external_session([spec.Component(spec.Sphere3(), name, base=CENTER)])).session_id
    rng = np.random.default_rng(7)
    env.reset(seed=3)
    for _ in range(6):
        a = env.action_space.sample() if param != "bpp" else rng.standard_normal(4)
        _, reward, term, _, info = env.step(a)
        assert term
        q = info["manifold_action"]
        values = env.learner_values(a)
        r = client.act(session_id=direct, tangent_action=values)
        np.testing.assert_array_equal(q, spec.from_point(r.action[0]))  # bit-identical
        # and the independent formula
        if param == "grl":
            want = geo.sphere_exp_coords(CENTER, a)
            want = want if np.dot(want, CENTER) >= 0 else -want
        elif param == "gpp":
            want = geo.gpp(CENTER, a)
        else:
            want = geo.to_hemisphere(a / np.linalg.norm(a), CENTER)  # bpp: the policy's own quaternion (± is the same rotation)
        np.testing.assert_allclose(q, want, atol=1e-12)
        assert reward == pytest.approx(-geo.quat_distance(env.unwrapped.reference(), q))
        client.report_return(direct, r.episode_id, episode_return=reward)
        env.reset()
    env.flush()
    st = client.get_session(env.session_id).status
    assert st.evaluations == 6  # every episode reported


@pytest.mark.parametrize("param", ["grl", "cholesky", "mandel"])
def test_spd_wrapper_actions_equal_the_servers_mapping(client, param):
    base = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 0.7]])
    env = rl.GrlActionWrapper(envs.WahbaSpdEnv(n_vectors=5), client, param, bases=[base])
    direct = client.create_session(spec.external_session([spec.Component(spec.Spd(3), param, base=base)])).session_id
    env.reset(seed=1)
    for _ in range(4):
        a = env.action_space.sample()
        _, reward, _, _, info = env.step(a)
        r = client.act(session_id=direct, tangent_action=a.astype(float))
        np.testing.assert_array_equal(info["manifold_action"], spec.from_point(r.action[0]))
        if param == "grl":
            np.testing.assert_allclose(info["manifold_action"], geo.spd_exp_coords(base, a), rtol=1e-9, atol=1e-12)
        elif param == "cholesky":
            np.testing.assert_allclose(info["manifold_action"], geo.cholesky_param(base, a), rtol=1e-9, atol=1e-12)
        assert geo.is_spd(info["manifold_action"])
        env.reset()
    env.close()


def test_product_env_and_observation_mapping(client):
    env = ProductEnv()
    w = rl.GrlActionWrapper(env, client, "grl")
    assert w.observation_space.shape == (3 + 6 + 2,)
    obs, _ = w.reset(seed=0)
    raw = env.last_obs
    back = w.obs_mapper.unmap(obs)
    # Round trip: quaternions up to sign (mapped onto the base's hemisphere), SPD and R^n exactly.
    assert abs(abs(np.dot(back[0], raw[0])) - 1.0) < 1e-6
    np.testing.assert_allclose(back[1], raw[1], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(back[2], raw[2], rtol=1e-6)
    # The coordinates are the server's too: G-RL at the observation base maps them back.
    sid = client.create_session(spec.external_session([spec.Component(spec.Sphere3()), spec.Component(spec.Spd(3))])).session_id
    r = client.act(session_id=sid, tangent_action=obs[:9].astype(float))
    assert abs(abs(np.dot(spec.from_point(r.action[0]), raw[0])) - 1.0) < 1e-6
    np.testing.assert_allclose(spec.from_point(r.action[1]), raw[1], rtol=1e-5, atol=1e-6)
    # A three-step episode: the env receives a tuple of manifold values.
    for t in range(3):
        _, _, term, _, info = w.step(np.zeros(11, dtype=np.float32))
    assert term
    q, s, v = env.received[-1]
    np.testing.assert_allclose(q, [1, 0, 0, 0])
    np.testing.assert_allclose(s, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(v, [0, 0])
    w.close()
    assert client.get_session(w.session_id).status.evaluations == 1


def test_observation_mapper_round_trip_many_points():
    rng = np.random.default_rng(0)
    base_q = envs.random_quaternion(rng)
    base_s = envs.random_spd(rng)
    m = rl.ObservationMapper([spec.Sphere3(), spec.Spd(3)], [base_q, base_s])
    for _ in range(50):
        q = envs.random_quaternion(rng) * rng.choice([-1, 1])
        s = envs.random_spd(rng, log_eig_range=2.0)
        c = m.map((q, s))
        assert np.linalg.norm(c[:3]) <= np.pi / 2 + 1e-6  # the base's hemisphere
        q2, s2 = m.unmap(c.astype(float))
        assert abs(abs(np.dot(q, q2)) - 1) < 1e-6
        np.testing.assert_allclose(s2, s, rtol=1e-4, atol=1e-5)
        # and the coordinates are geodesic distances from the base
        assert np.linalg.norm(c[3:]) == pytest.approx(geo.spd_distance(base_s, s), rel=1e-5)


def test_bad_action_raises_the_typed_error(client):
    w = rl.GrlActionWrapper(envs.WahbaQuatEnv(n_vectors=3), client, "grl")
    w.reset(seed=0)
    with pytest.raises(g.InvalidArgument) as e:
        w.step(np.array([0.1, 0.2]))
    assert "expected 3 values, got 2" in e.value.message
    with pytest.raises(g.InvalidArgument):
        w.step(np.array([0.1, np.nan, 0.0]))
    w.close()


def test_bad_reference_is_refused_by_the_server(client):
    env = envs.WahbaQuatEnv(n_vectors=3)
    env.reference = lambda: np.array([1.0, 1.0, 0.0, 0.0])  # not a unit quaternion
    w = rl.GrlActionWrapper(env, client, "grl")
    w.reset(seed=0)
    with pytest.raises(g.InvalidArgument) as e:
        w.step(np.zeros(3))
    assert "reference" in e.value.message
    w.close()


@pytest.mark.parametrize("param,report", [("grl", "batched"), ("bpp", "batched"), ("grl", "async")])
def test_vec_wrapper_one_request_per_vector_step(client, param, report):
    n, steps = 4, 10
    venv = rl.GrlVecEnvWrapper(DummyVecEnv([lambda: envs.WahbaQuatEnv(n_vectors=5)] * n), client, param, report=report)
    venv.seed(11)
    venv.reset()
    before = dict(client.calls)
    rng = np.random.default_rng(0)
    all_rewards = []
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (n, venv.action_space.shape[0])).astype(np.float32)
        _, rewards, dones, infos = venv.step(actions)
        all_rewards.extend(float(r) for r in rewards)
        assert dones.all()
        for i in range(n):
            q = infos[i]["manifold_action"]
            if param == "grl":
                want = geo.sphere_exp_coords(geo.IDENTITY_QUAT, actions[i].astype(float))
                want = want if want[0] >= 0 else -want
            else:
                want = geo.to_hemisphere(actions[i].astype(float) / np.linalg.norm(actions[i].astype(float)), geo.IDENTITY_QUAT)
            np.testing.assert_allclose(q, want, atol=1e-7)
    calls = lambda op: client.calls[op] - before.get(op, 0)  # noqa: E731
    assert calls("act_batch") == steps  # one round trip per vector step
    venv.flush()
    assert calls("act") == 0
    if report == "batched":
        # Each step's returns rode in the next ActBatch; flush sent the last step's.
        assert calls("act_batch") == steps + 1
        assert calls("report_return") == 0
    else:
        assert calls("report_return") == n * steps  # one per finished episode
    status = client.get_session(venv.session_id).status
    assert status.evaluations == n * steps
    assert status.best_return == pytest.approx(max(all_rewards), abs=1e-12)
    venv.flush()
    assert calls("act_batch") == (steps + 1 if report == "batched" else steps), "nothing left to send"
    venv.close()


def test_vec_wrapper_batched_returns_are_typed_errors(grpc_client):
    venv = rl.GrlVecEnvWrapper(DummyVecEnv([lambda: envs.WahbaQuatEnv(n_vectors=5)] * 2), grpc_client, "grl")
    venv.reset()
    venv.step(np.zeros((2, 3), np.float32))
    grpc_client.close_session(venv.session_id)  # the pending returns' session is gone
    with pytest.raises(g.NotFound) as e:
        venv.flush()
    assert venv.session_id in e.value.message
    with pytest.raises(ValueError, match="report must be"):
        rl.GrlVecEnvWrapper(DummyVecEnv([lambda: envs.WahbaQuatEnv(n_vectors=5)]), grpc_client, "grl", report="later")
    venv.venv.close()


def test_vec_wrapper_matches_the_single_env_wrapper(grpc_client):
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, (3, 6)).astype(np.float32)
    venv = rl.GrlVecEnvWrapper(DummyVecEnv([lambda: envs.WahbaSpdEnv(n_vectors=4)] * 3), grpc_client, "grl")
    venv.reset()
    _, _, _, infos = venv.step(actions)
    single = rl.GrlActionWrapper(envs.WahbaSpdEnv(n_vectors=4), grpc_client, "grl")
    single.reset(seed=0)
    for i in range(3):
        _, _, _, _, info = single.step(actions[i])
        np.testing.assert_array_equal(info["manifold_action"], infos[i]["manifold_action"])
        single.reset()
    venv.close()
    single.close()


def test_local_wrapper_is_the_same_mapping(grpc_client):
    rng = np.random.default_rng(2)
    for env_fn, param in [(envs.WahbaQuatEnv, "gpp"), (envs.WahbaQuatEnv, "grl"), (envs.WahbaQuatEnv, "bpp"), (envs.WahbaSpdEnv, "grl"), (envs.WahbaSpdEnv, "cholesky")]:
        remote = rl.GrlActionWrapper(env_fn(n_vectors=3), grpc_client, param)
        local = rl.LocalMapWrapper(env_fn(n_vectors=3), param)
        assert remote.action_space == local.action_space
        remote.reset(seed=0)
        local.reset(seed=0)
        for _ in range(3):
            a = rng.uniform(-1, 1, remote.action_space.shape)
            _, r1, _, _, i1 = remote.step(a)
            _, r2, _, _, i2 = local.step(a)
            np.testing.assert_allclose(i1["manifold_action"], i2["manifold_action"], rtol=1e-9, atol=1e-12)
            assert r1 == pytest.approx(r2, abs=1e-9)
            remote.reset()
            local.reset()
        remote.close()


def test_wrapper_refuses_bad_configuration(grpc_client):
    with pytest.raises(ValueError):
        rl.GrlActionWrapper(envs.WahbaSpdEnv(), grpc_client, "gpp")
    with pytest.raises(ValueError):
        rl.GrlActionWrapper(envs.WahbaSpdEnv(), grpc_client, "bpp")
    with pytest.raises(ValueError):
        rl.GrlActionWrapper(gym.make("CartPole-v1"), grpc_client, "grl")


@pytest.mark.parametrize("report", ["batched", "async"])
def test_a_failed_background_report_is_raised(client, report):
    w = rl.GrlActionWrapper(envs.WahbaQuatEnv(n_vectors=3), client, "grl", report=report)
    w.reset(seed=0)
    w.step(np.zeros(3))  # a real episode, reported with the next step or in the background
    w._returns.finished(w.session_id, "no-such-episode", [1.0])
    with pytest.raises(g.NotFound):
        w.flush()
    w.flush()  # raised once; the wrapper keeps working
    w.reset()
    w.step(np.zeros(3))
    w.close()
    assert client.get_session(w.session_id).status.evaluations == 2


def test_single_env_wrapper_one_round_trip_per_step(client):
    """Batched reports: each step is one ActBatch carrying the previous episode's return."""
    w = rl.GrlActionWrapper(envs.WahbaQuatEnv(n_vectors=3), client, "grl")
    before = dict(client.calls)
    calls = lambda op: client.calls[op] - before.get(op, 0)  # noqa: E731
    rewards = []
    w.reset(seed=1)
    for _ in range(5):
        _, r, terminated, _, _ = w.step(np.full(3, 0.1))
        assert terminated  # one-step episodes
        rewards.append(r)
        w.reset()
    assert (calls("act_batch"), calls("act"), calls("report_return")) == (5, 0, 0)
    w.flush()
    assert calls("act_batch") == 6
    status = client.get_session(w.session_id).status
    assert status.evaluations == 5
    assert status.best_return == pytest.approx(max(rewards), abs=1e-12)
    w.close()


def test_a_batched_return_does_not_wait_for_a_step_that_never_comes(client):
    """An eval env's last return is sent alone after report_max_delay, well inside the lease."""
    import time

    w = rl.GrlActionWrapper(envs.WahbaQuatEnv(n_vectors=3), client, "grl", report_max_delay=0.2)
    w.reset(seed=3)
    _, r, terminated, _, _ = w.step(np.zeros(3))
    assert terminated
    deadline = time.monotonic() + 10.0
    while client.get_session(w.session_id).status.evaluations == 0:
        assert time.monotonic() < deadline, "the pending return was never sent"
        time.sleep(0.05)
    assert client.get_session(w.session_id).status.best_return == pytest.approx(r, abs=1e-12)
    w.close()
    with pytest.raises(ValueError, match="max_delay"):
        rl.GrlActionWrapper(envs.WahbaQuatEnv(n_vectors=3), client, "grl", report_max_delay=0)


def test_status_errors_survive_pickling():
    """Raised in a multiprocessing worker, they reach the parent intact."""
    import pickle

    e = pickle.loads(pickle.dumps(g.NotFound(5, "episode 'x' not found", "report_return")))
    assert isinstance(e, g.NotFound) and (e.code, e.message, e.op) == (5, "episode 'x' not found", "report_return")
    assert str(e) == str(g.NotFound(5, "episode 'x' not found", "report_return"))


@pytest.mark.parametrize("report", ["batched", "async", "sync"])
def test_on_lost_skip_counts_lost_returns_and_starts_lost_episodes_again(client, report):
    """``on_lost="skip"``: a step of an episode the server does not know starts a new
    server-side episode (the env's goes on), a return of an unknown episode is counted as lost;
    both are only counted, and every real episode is still counted once by the server.
    ``"raise"`` (default) raises the same step."""
    w = rl.GrlActionWrapper(ProductEnv(), client, "grl", report=report, on_lost="skip")
    w.reset(seed=0)
    a = np.zeros(w.action_space.shape)
    w.step(a)
    w._episode_id = "gone"  # as if the server had lost the open episode (a restart)
    _, _, terminated, _, _ = w.step(a)
    assert not terminated and w.last_response.episode_id != "gone" and w.last_response.step == 0
    _, _, terminated, _, _ = w.step(a)  # the env's third step ends it: the new episode's second
    assert terminated
    w._returns.finished(w.session_id, "no-such-episode", [1.0])
    w.reset()
    for _ in range(3):
        w.step(a)
    w.flush()
    assert w.lost == {"returns_unknown": 0, "returns_lost": 1, "episodes_restarted": 1}
    assert client.get_session(w.session_id).status.evaluations == 2
    w.close()

    strict = rl.GrlActionWrapper(ProductEnv(), client, "grl", report=report)
    strict.reset(seed=0)
    strict.step(a)
    strict._episode_id = "gone"
    with pytest.raises(g.NotFound):
        strict.step(a)
    strict.close()
    with pytest.raises(ValueError, match="on_lost must be"):
        rl.GrlActionWrapper(ProductEnv(), client, "grl", on_lost="ignore")


def test_vec_wrapper_on_lost_skip_starts_only_the_lost_sub_episode_again(grpc_client):
    venv = rl.GrlVecEnvWrapper(DummyVecEnv([ProductEnv] * 3), grpc_client, "grl", on_lost="skip")
    venv.reset()
    actions = np.zeros((3, venv.action_space.shape[0]), np.float32)
    venv.step(actions)
    kept = list(venv._episode_ids)
    venv._episode_ids[1] = "gone"
    venv.step(actions)
    assert venv._episode_ids[0] == kept[0] and venv._episode_ids[2] == kept[2]
    assert venv._episode_ids[1] not in ("gone", kept[1])
    assert venv._steps == [2, 1, 2]
    venv.step(actions)  # sub-envs 0 and 2 end their episodes; 1's server episode goes on
    venv.step(actions)
    venv.flush()
    assert venv.lost == {"returns_unknown": 0, "returns_lost": 0, "episodes_restarted": 1}
    # Episodes ended: 0 and 2 after 3 steps (reported), 1 after the env's 3 steps (its new
    # server episode, 2 steps, reported then); the lost first part of 1 was never reported.
    assert grpc_client.get_session(venv.session_id).status.evaluations == 3
    venv.close()
