"""Errors a user can cause. The CLI prints them as one line and exits with code 2."""


class TD3WalkerError(Exception):
    """Base class: bad input from the user, never a bug in td3walker."""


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
