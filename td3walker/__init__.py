"""td3walker: TD3 that teaches BipedalWalker to walk, fast, on a CPU.

The public API:

- ``TD3Config``: the configuration (``TD3Config.preset("walker")``, ``.override(key, value)``).
- ``train(config, run_dir=None) -> RunResult``; ``resume(run_dir)`` continues a run;
  ``branch(run_dir, new_dir, {"section.key": value})`` continues it in a new directory with
  some settings changed (a fine-tune); ``restart(run_dir)`` starts again a run stopped before
  its first checkpoint.
- ``evaluate(policy, env_id=None, episodes=10, seed=0) -> EvalResult``: deterministic,
  on the unmodified env and its true reward.
- ``load_policy(path) -> Policy``: a policy file, a run directory (its average if training kept
  one, else its best policy), or an env id (``"BipedalWalker-v3"``) for the policy shipped in the package.
- ``average(run_dir, from_step=0, to_step=None) -> Policy``: the weight average of the
  policies a run evaluated in that window of env steps.
- ``compare(policies, env_id=None, episodes=100, seed=0)``: policies on the same episodes,
  each with its paired difference to the first.
- ``report(run_dir, thresholds=None, snapshots=False)``: when a run first reached each score, and how it held.
- ``export_onnx(policy, path)``: the actor as an ONNX model (the ``onnx`` extra).
- ``Policy``: ``policy(obs)`` gives float32 actions (computed in float64, rounded once), numpy only.
- ``Ensemble([policy, ...])``: acts with the mean of its policies' actions (``evaluate`` takes it).
"""

from td3walker.api import average, branch, compare, evaluate, export_onnx, load_policy, report, restart, resume, train
from td3walker.config import TD3Config
from td3walker.policy import Ensemble, Policy

__all__ = ["TD3Config", "train", "resume", "restart", "branch", "evaluate", "load_policy", "average", "compare",
           "report", "export_onnx", "Policy", "Ensemble"]
__version__ = "0.1.0"
