"""User-facing failures: each carries one line that names the input and the cause."""


class ScopeError(Exception):
    """An error the CLI prints as one line (no traceback) before exiting non-zero."""


class DecodeError(ScopeError):
    """A source that broke after some frames: the frames before it are good and are kept."""
