"""The package's public names stay the functions they are, whatever submodules get imported."""

import subprocess
import sys



def test_public_api_names_are_callables_after_training_imports():
    import td3walker.loop  # noqa: F401  (what train() imports lazily)

    for name in td3walker.__all__:
        assert callable(getattr(td3walker, name)), name


def test_acting_and_evaluating_do_not_import_jax():
    code = ("import sys, td3walker; td3walker.evaluate('BipedalWalker-v3', episodes=1); "
            "print('jax' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
