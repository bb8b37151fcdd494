"""The package's public API: its names, what acting imports, and which policy a run directory stands for."""

import shutil
import subprocess
import sys

import pytest

import td3walker
from td3walker.api import policy_path, shipped_policy_path
from td3walker.errors import PolicyFileError


def test_public_api_names_are_callables_after_training_imports():
    import td3walker.loop  # noqa: F401  (what train() imports lazily)

    assert set(td3walker.__all__) == {"TD3Config", "train", "resume", "restart", "branch", "evaluate", "load_policy",
                                      "average", "compare", "report", "export_onnx", "Policy", "Ensemble"}
    for name in td3walker.__all__:
        assert callable(getattr(td3walker, name)), name


def test_acting_and_evaluating_do_not_import_jax():
    code = ("import sys, td3walker; td3walker.evaluate('BipedalWalker-v3', episodes=1); "
            "print('jax' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_run_directory_stands_for_its_average_then_its_best_then_its_final_policy(tmp_path):
    with pytest.raises(PolicyFileError, match="holds no average.safetensors or best.safetensors or policy"):
        policy_path(tmp_path)
    shipped = shipped_policy_path("BipedalWalker-v3")
    for name in ("policy.safetensors", "best.safetensors", "average.safetensors"):  # as training writes them
        shutil.copy(shipped, tmp_path / name)
        assert policy_path(tmp_path) == tmp_path / name
