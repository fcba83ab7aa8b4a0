"""The error types every dslp package raises; only the `cli.py` modules turn them into exit codes."""


class DslpError(Exception):
    """Base of every error dslp raises on purpose; the message says what to do about it."""


class ConfigError(DslpError):
    """A configuration file or command-line value is wrong (exit code 2)."""


class CodecError(DslpError):
    """A message or stored record cannot be decoded: truncated, wrong version, wrong type or dtype, oversize."""


class SampleError(CodecError):
    """A sample decodes but makes no sense (replay/validate.py): refused, counted by `reason`, never stored."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"sample refused ({reason}): {detail}; fix the sender's sample builder")
        self.reason = reason


class ReplayError(DslpError):
    """The replay store or daemon cannot do what was asked."""


class WeightsError(DslpError):
    """A weights file or announcement is refused."""


class SensorError(DslpError):
    """A sensor source cannot produce frames."""


class WorkerError(DslpError):
    """A child process failed (the message holds its traceback) or exited without answering."""
