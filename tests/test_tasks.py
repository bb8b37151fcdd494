"""Beyond the walker: LunarLander's failure and success on real episodes, plain TD3 on any Box
task, `train --env`, and policies exported to ONNX run in onnxruntime."""

import gymnasium
import numpy as np
import pytest
from gymnasium.envs.box2d.lunar_lander import heuristic

import td3walker
from td3walker import TD3Config
from td3walker.cli import main
from td3walker.envs import make_env
from td3walker.logs import read_csv

from test_policy import random_policy

LUNAR = "LunarLanderContinuous-v3"


def land(env, obs):  # gymnasium's own heuristic pilot: it lands
    return heuristic(env.unwrapped, obs)


def free_fall(env, obs):  # engines off: it crashes
    return np.array([-1.0, 0.0], np.float32)


def off_screen(env, obs):  # gymnasium's pilot, told it is far left of the pad: it flies off to the right
    seen = obs.copy()
    seen[0] -= 3.0
    return heuristic(env.unwrapped, seen)


def hover(env, obs):  # holds its height until the time limit
    return np.array([np.clip(8 * (0.8 - obs[1]) - 8 * obs[3], -1, 1), heuristic(env.unwrapped, obs)[1]], np.float32)


def play(pilot, seed, **options):
    env = make_env(LUNAR, **options)
    obs, _ = env.reset(seed=seed)
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(pilot(env, obs))
        steps += 1
        if terminated or truncated:
            return steps, reward, terminated, truncated, info


@pytest.mark.parametrize("seed", [1, 2])
def test_a_lander_crash_is_the_failure_its_landing_the_success_and_a_time_out_neither(seed):
    _, reward, terminated, truncated, info = play(free_fall, seed)
    assert terminated and not truncated and info["fell"] and not info["reached_goal"] and reward == -100
    _, reward, terminated, truncated, info = play(land, seed)
    assert terminated and not truncated and info["reached_goal"] and not info["fell"] and reward == 100
    steps, _, terminated, truncated, info = play(hover, seed)
    assert steps == 1000 and truncated and not terminated and not info["fell"] and not info["reached_goal"]


@pytest.mark.parametrize("seed", [1, 2])
def test_by_outcome_tells_a_crash_on_the_hull_from_one_off_the_screen(seed):
    from td3walker.outcomes import LANDER, endings

    for pilot, name in ((free_fall, "crash: on its hull"), (off_screen, "crash: off the screen")):
        env = make_env(LUNAR)
        obs, _ = env.reset(seed=seed)
        terminated = truncated = False
        while not (terminated or truncated):
            obs, reward, terminated, truncated, info = env.step(pilot(env, obs))
        outcomes, failure = endings(env)
        assert info["fell"] and reward == -100 and failure(env.unwrapped) == name
        assert outcomes(env.unwrapped) == LANDER
    assert LANDER == ("landing", "time limit", "crash: on its hull", "crash: off the screen")


def test_by_outcome_reads_the_walkers_and_the_lander_and_says_so_of_no_other_task():
    from td3walker.envs import OUTCOMES
    from td3walker.outcomes import ENDINGS, HARDCORE, WALKER, endings, reads

    assert [reads(env_id) for env_id in ("BipedalWalker-v3", "BipedalWalkerHardcore-v3", LUNAR, "Pendulum-v1")] \
        == [True, True, True, False]
    assert {reader for _, reader, _ in OUTCOMES} == set(ENDINGS)  # every task whose outcome envs reads is named here
    for env_id, names in (("BipedalWalker-v3", WALKER), ("BipedalWalkerHardcore-v3", HARDCORE)):
        env = make_env(env_id)
        outcomes, _ = endings(env)
        assert outcomes(env.unwrapped) == names
        env.close()


def test_the_training_wrappers_on_the_lander_penalise_a_crash_and_bootstrap_a_landing():
    options = {"fall_reward": -1.0, "terminal_on_fall_only": True}
    _, reward, terminated, _, info = play(free_fall, 1, **options)
    assert terminated and reward == -1.0 and info["true_reward"] == -100  # training only: the true reward stays
    _, reward, terminated, truncated, info = play(land, 1, **options)
    assert truncated and not terminated and reward == 100  # a landing bootstraps, like the time limit
    steps, _, terminated, truncated, _ = play(hover, 1, **options)
    assert steps == 1000 and truncated and not terminated


def test_the_papers_default_td3_makes_a_time_out_terminal_too_on_any_task():
    """env.timeout_terminal: the time limit ends the episode as terminated (no bootstrap), on the
    lander's hover and on Pendulum, a task without failures; a crash and a landing stay terminal."""
    steps, _, terminated, truncated, info = play(hover, 1, timeout_terminal=True)
    assert steps == 1000 and terminated and not truncated and not info["fell"]
    for pilot, seen in ((free_fall, "fell"), (land, "reached_goal")):
        _, _, terminated, truncated, info = play(pilot, 1, timeout_terminal=True)
        assert terminated and not truncated and info[seen]
    for timeout_terminal in (False, True):
        env = make_env("Pendulum-v1", timeout_terminal=timeout_terminal)
        env.reset(seed=0)
        ends = [env.step(np.zeros(1, np.float32))[2:4] for _ in range(200)]
        assert ends[:-1] == [(False, False)] * 199 and ends[-1] == ((True, False) if timeout_terminal else (False, True))
    from td3walker.collect import Collector
    from td3walker.envs import TimeOutTerminal

    config = TD3Config.preset("td3").override("env.id", "Pendulum-v1").override("env.timeout_terminal", True)
    wrapper, found = Collector(config).env, False
    while hasattr(wrapper, "env") and not found:  # the training env carries the switch
        found, wrapper = isinstance(wrapper, TimeOutTerminal), wrapper.env
    assert found
    with pytest.raises(td3walker.errors.ConfigError, match="env.timeout_terminal"):
        TD3Config.preset("walker").override("env.timeout_terminal", True)  # walker: only a fall is terminal
    with pytest.raises(td3walker.errors.EnvError, match="contradict"):
        make_env(LUNAR, terminal_on_fall_only=True, timeout_terminal=True)


def test_evaluate_and_compare_name_a_landers_crashes_and_landings_and_nothing_on_a_task_without_them(tmp_path,
                                                                                                     capsys):
    lander = random_policy(np.random.default_rng(0), obs=8, act=2).save(tmp_path / "l.safetensors", env_id=LUNAR)
    assert main(["evaluate", str(lander), "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "crashes" in out and "landings" in out and "falls" not in out
    assert main(["compare", str(lander), str(lander), "--episodes", "2"]) == 0
    header = capsys.readouterr().out.splitlines()[1].split()
    assert header[header.index("min") + 1:][:2] == ["crashes", "landings"] and "falls" not in header
    pendulum = random_policy(np.random.default_rng(0), obs=3, act=1).save(tmp_path / "p.safetensors",
                                                                          env_id="Pendulum-v1")
    assert main(["evaluate", str(pendulum), "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "falls" not in out and "goals" not in out and "mean length 200" in out
    assert main(["compare", str(pendulum), str(pendulum), "--episodes", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "falls" not in lines[1] and "goals" not in lines[1] and lines[2].split()[-1] == "-"


def test_a_failure_switch_on_a_task_without_failure_says_what_to_do(tmp_path, capsys):
    assert main(["train", "--set", "env.id=Pendulum-v1", "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "need a task whose failure td3walker knows" in err and "--preset td3" in err
    assert len(err.strip().splitlines()) == 1
    assert main(["train", "--env", "NoSuchEnv-v0", "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "unknown or unusable env id 'NoSuchEnv-v0'" in err and len(err.strip().splitlines()) == 1


class Chosen(Exception):
    """Raised in place of training: the config the command line built."""


def test_train_env_picks_the_tasks_own_preset_else_plain_td3(tmp_path, monkeypatch):
    def record(config, run_dir, progress):
        raise Chosen(config.training.preset, config.env.id)

    monkeypatch.setattr("td3walker.api.train", record)
    for argv, expected in (([LUNAR], ("lunar", LUNAR)), (["BipedalWalkerHardcore-v3"], ("hardcore-plus",
                           "BipedalWalkerHardcore-v3")), (["Pendulum-v1"], ("td3", "Pendulum-v1")),
                           (["Pendulum-v1", "--preset", "walker-baseline"], ("walker-baseline", "Pendulum-v1"))):
        with pytest.raises(Chosen) as chosen:
            main(["train", "--env", *argv, "--run-dir", str(tmp_path / "r")])
        assert chosen.value.args == expected


def test_the_td3_preset_learns_pendulum(tmp_path):
    config = TD3Config.preset("td3")
    for key, value in (("env.id", "Pendulum-v1"), ("algorithm.hidden_width", 64), ("algorithm.learning_starts", 1000),
                       ("algorithm.batch_size", 128), ("algorithm.actor_lr", 1e-3), ("algorithm.critic_lr", 1e-3),
                       ("training.total_steps", 8000), ("training.eval_every", 4000), ("training.eval_episodes", 5)):
        config = config.override(key, value)
    result = td3walker.train(config, tmp_path / "run", tensorboard=False)
    final = td3walker.evaluate(result.policy_path, "Pendulum-v1", episodes=5, seed=100)
    assert final.mean > -400, f"Pendulum mean return {final.mean:.0f} after 8000 steps"


def test_a_run_that_ends_before_learning_starts_is_warned_about(tmp_path):
    config = TD3Config.preset("td3").override("training.total_steps", 300).override("training.eval_every", 0)
    with pytest.warns(UserWarning, match="this run takes random actions only and learns nothing"):
        result = td3walker.train(config, tmp_path / "run", tensorboard=False)
    assert result.updates == 0


@pytest.mark.parametrize("env_id", ["BipedalWalker-v3", "BipedalWalkerHardcore-v3"])
def test_a_shipped_policy_exported_to_onnx_acts_as_the_numpy_policy_in_onnxruntime(tmp_path, capsys, env_id):
    import onnx
    import onnxruntime

    out = tmp_path / "policy.onnx"
    assert main(["export", env_id, "--onnx", str(out)]) == 0
    policy = td3walker.load_policy(env_id)
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    for n in (1, 7, 256):  # a dynamic batch
        obs = np.random.default_rng(n).standard_normal((n, policy.obs_dim)).astype(np.float32)
        (action,) = session.run(["action"], {"obs": obs})
        assert action.shape == (n, policy.act_dim)
        # onnxruntime's float32 sums round up to ~4e-5 away from the policy's float64 at width 256
        # (docs/export.md)
        np.testing.assert_allclose(action, policy(obs), atol=1e-4)
        assert (action >= policy.action_low).all() and (action <= policy.action_high).all()
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props["env_id"] == f'"{env_id}"'


def test_export_bad_input_is_one_line(tmp_path, capsys):
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"garbage")
    for argv, message in ((["export", str(corrupt), "--onnx", str(tmp_path / "a.onnx")], "not a readable safetensors"),
                          (["export", "BipedalWalker-v3", "--onnx", str(tmp_path / "a.txt")], "must be a .onnx file"),
                          (["export", "BipedalWalker-v3", "--onnx", str(tmp_path / "no" / "a.onnx")], "no folder")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1


def test_a_mujoco_task_trains_with_plain_td3_and_refuses_a_failure_switch(tmp_path, capsys):
    """MuJoCo's Hopper-v5 (the `[mujoco]` extra): `--env` picks the td3 preset; its episodes end
    where gymnasium ends them (a fall terminates, 1,000 steps truncate); the walkers' failure
    switches are refused, since td3walker does not read Hopper's failure."""
    run = tmp_path / "hopper"
    assert main(["train", "--env", "Hopper-v5", "--steps", "600", "--set", "algorithm.learning_starts=300",
                 "--set", "algorithm.hidden_width=32", "--eval-every", "600", "--set", "training.eval_episodes=1",
                 "--run-dir", str(run), "--quiet"]) == 0
    assert "finished: 600 env steps" in capsys.readouterr().out
    config = TD3Config.from_toml(run / "config.toml")
    assert (config.training.preset, config.env.id) == ("td3", "Hopper-v5")
    lengths = [int(row["length"]) for row in read_csv(run / "episodes.csv")]
    assert len(lengths) >= 2  # random and early actions: episodes end in falls, long before 600 steps
    env, plain = make_env("Hopper-v5"), gymnasium.make("Hopper-v5")
    assert env.spec.max_episode_steps == plain.spec.max_episode_steps == 1000
    rng = np.random.default_rng(0)
    env.reset(seed=5)
    plain.reset(seed=5)
    for _ in range(1000):  # the same actions: the same ends, as gymnasium's
        action = rng.uniform(-1, 1, 3).astype(np.float32)
        _, reward, terminated, truncated, info = env.step(action)
        _, plain_reward, plain_terminated, plain_truncated, _ = plain.step(action)
        assert (reward, terminated, truncated) == (plain_reward, plain_terminated, plain_truncated)
        assert info["true_reward"] == plain_reward
        if terminated or truncated:
            break
    assert terminated  # a fall, within 1,000 random steps
    assert main(["train", "--env", "Hopper-v5", "--set", "env.fall_reward=-1", "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "not 'Hopper-v5'" in err and len(err.strip().splitlines()) == 1
