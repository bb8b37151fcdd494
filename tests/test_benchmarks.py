"""The benchmark scripts still run against the package's current API (they are not part of the
package, so nothing else imports them)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


@pytest.fixture(scope="module")
def throughput():
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import throughput
        yield throughput
    finally:
        sys.path.remove(str(BENCHMARKS))


@pytest.mark.slow
def test_throughput_times_an_update_and_counts_its_flops(throughput):
    assert throughput.update_seconds(8, n_chunks=1, chunk=4) > 0
    small_flops, wide_flops, half_batch_flops = (throughput.update_flops(8), throughput.update_flops(16),
                                                 throughput.update_flops(8, batch_size=128))
    assert 0 < small_flops < wide_flops
    assert 0.4 * small_flops < half_batch_flops < 0.6 * small_flops  # an update's work scales with its batch


def test_throughput_names_a_missing_peer_library_before_measuring(throughput, monkeypatch, capsys):
    real_find_spec = throughput.importlib.util.find_spec
    monkeypatch.setattr(throughput.importlib.util, "find_spec",
                        lambda name, *a: None if name == "sbx" else real_find_spec(name, *a))
    monkeypatch.setattr(throughput, "env_step_seconds", lambda: pytest.fail("measured before checking the peers"))
    monkeypatch.setattr(sys, "argv", ["throughput.py", "--peers", "sbx"])
    with pytest.raises(SystemExit) as stop:
        throughput.main()
    assert stop.value.code == 2
    assert "--peers sbx needs sbx: pip install -e '.[bench]'" in capsys.readouterr().err


@pytest.mark.parametrize("argv, named", [
    (["--learning-starts", "100"], "td3walker refuses --widths 120 --batch-sizes 256: 'algorithm.learning_starts' "
                                    "must be >= batch_size (256), got 100"),
    (["--batch-sizes", "64", "512", "--learning-starts", "300"],
     "td3walker refuses --widths 120 --batch-sizes 512: 'algorithm.learning_starts' must be >= batch_size (512), got 300"),
    (["--steps", "0"], "--steps must be >= 1"),
    (["--widths", "0"], "--widths and --batch-sizes must be positive integers"),
])
def test_throughput_refuses_bad_flags_in_one_line_before_measuring(throughput, monkeypatch, capsys, argv, named):
    monkeypatch.setattr(throughput, "env_step_seconds", lambda: pytest.fail("measured before checking the flags"))
    monkeypatch.setattr(sys, "argv", ["throughput.py", "--peers", *argv])
    with pytest.raises(SystemExit) as stop:
        throughput.main()
    assert stop.value.code == 2
    assert named in capsys.readouterr().err


def write_shippable_run(run):
    """A run of three evaluated policies (1000, 2000, 3000 env steps) with its logs, as ship_policy reads it."""
    import numpy as np
    from test_policy import write_run_policies

    import td3walker

    members = write_run_policies(run, np.random.default_rng(9), (1000, 2000, 3000))
    (run / "config.toml").write_text(td3walker.TD3Config.preset("walker").to_toml())
    members[3000].save(run / "policy.safetensors", steps_trained=3000, episodes_trained=30)
    (run / "evaluations.csv").write_text(
        "env_steps,episodes,mean,std,min,max,fall_rate,goal_rate,mean_length,wall_seconds\n"
        + "".join(f"{s},{s // 100},-100,1,-101,-99,1,0,50,{s / 10}\n" for s in (1000, 2000, 3000)))
    (run / "episodes.csv").write_text(
        "episode,env_steps,return,training_return,length,fell,reached_goal,sigma,wall_seconds\n"
        + "".join(f"{e},{e * 100},-100,-1,100,1,0,0.1,{e * 10}\n" for e in range(1, 31)))
    (run / "hosts.csv").write_text("started,env_steps,cores,cpu,device,python,jax,td3walker\n"
                                   "2026-12-01T10:00:00+00:00,0,2,Some CPU,cpu,3.11.7,0.4.1,0.1.0\n"
                                   "2026-12-02T10:00:00+00:00,2000,16,Other CPU,cpu,3.11.7,0.4.1,0.1.0\n")
    return members


def test_ship_policy_average_writes_the_average_and_its_card(tmp_path):
    import numpy as np

    import td3walker

    run = tmp_path / "run"
    members = write_shippable_run(run)
    out = tmp_path / "shipped"
    subprocess.run([sys.executable, str(BENCHMARKS / "ship_policy.py"), str(run), "--name", "test-policy",
                    "--command", "td3walker train ...", "--average", "2000:3000", "--episodes", "1",
                    "--out-dir", str(out)], capture_output=True, text=True, check=True)
    shipped = td3walker.load_policy(out / "test-policy.safetensors")
    assert shipped.metadata["averaged_steps"] == [2000, 3000]
    np.testing.assert_allclose(shipped.layers[0]["w"], (members[2000].layers[0]["w"] + members[3000].layers[0]["w"]) / 2,
                               rtol=1e-6, atol=1e-6)
    card = (out / "test-policy.md").read_text()
    assert "the weight average of the 2 policies the run evaluated from 2000 to 3000 env steps" in card
    assert "| fall |" in card and "--by-outcome" in card  # how its episodes ended (v3: no obstacle to name)
    assert "- first evaluation >= 300: none" in card
    assert ("- machine: 2 cores (Some CPU), no GPU, Python 3.11.7 from env step 0 (2026-12-01); 16 cores (Other CPU), "
            "no GPU, Python 3.11.7 from env step 2000 (2026-12-02); card written") in card  # where it trained
    assert (out / "test-policy.png").stat().st_size > 0


def test_ship_policy_stops_on_a_truncated_hosts_file_with_one_line_before_evaluating(tmp_path):
    run = tmp_path / "run"
    write_shippable_run(run)
    with open(run / "hosts.csv", "a") as f:
        f.write("2026-12-03T10:00:00+00:00,3000,2,Some")  # a row cut off by a full disk or a kill
    out = tmp_path / "shipped"
    done = subprocess.run([sys.executable, str(BENCHMARKS / "ship_policy.py"), str(run), "--name", "test-policy",
                           "--command", "td3walker train ...", "--average", "2000:3000", "--episodes", "1",
                           "--out-dir", str(out)], capture_output=True, text=True)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "hosts.csv: line 4 is not a hosts row (no device, python, jax, td3walker)" in done.stderr.splitlines()[-1]
    assert not out.exists()  # nothing evaluated or written

