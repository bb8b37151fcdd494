"""Errors a user can cause. The CLI prints them as one line and exits with code 2.

A message may name the argument that was wrong through the ``ARG`` placeholder: Python
shows the argument's own name (``run_dir``), the command line its flag (``--run-dir``).
"""

ARG = "\x00arg\x00"  # the argument the error is about, named as the caller gave it
ARG_RESUME = "\x00resume\x00"  # the argument that continues a run: resume() in Python, --resume on the command line


def install_extra(extra: str) -> str:
    """How to add an optional extra, as README installs td3walker: from its clone."""
    return f"pip install -e '.[{extra}]' in td3walker's folder"


class TD3WalkerError(Exception):
    """Base class: bad input from the user, never a bug in td3walker."""

    def __init__(self, message: str, argument: str | None = None):
        super().__init__(message)
        self.message, self.argument = message, argument

    def render(self, names: dict[str, str] | None = None) -> str:
        """The message with its argument named as ``names`` says (default: the Python names)."""
        names = names or {}
        argument = names.get(self.argument, self.argument or "")
        return self.message.replace(ARG, argument).replace(ARG_RESUME, names.get("resume", "td3walker.resume()"))

    def __str__(self) -> str:
        return self.render()


class ConfigError(TD3WalkerError):
    """Unknown preset, section or key; wrong type; value out of range."""


class EnvError(TD3WalkerError):
    """Unknown env id, or an env td3walker cannot train on."""


class PolicyFileError(TD3WalkerError):
    """Missing, corrupt or mismatching policy file."""


class CheckpointError(TD3WalkerError):
    """Missing, corrupt or mismatching checkpoint."""


class TrainingDiverged(TD3WalkerError):
    """The learner's weights became NaN or infinite (usually too high learning rates)."""


class StorageError(TD3WalkerError):
    """A file could not be written: a full disk, a read-only file system, no permission."""
