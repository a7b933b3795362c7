"""Exception types a user can act on. The command line prints their message, no traceback."""


class EdgemocapError(Exception):
    """Base of every error edgemocap raises on purpose."""


class BadFileError(EdgemocapError):
    """An input file is missing, malformed or of the wrong kind. The message names the file."""


class ConfigError(EdgemocapError):
    """A configuration file or option is invalid. The message names the key."""


class MissingExtraError(EdgemocapError, ImportError):
    """An optional dependency is not installed. The message names the pip extra."""

    def __init__(self, package: str, extra: str, what: str = ""):
        hint = f"pip install 'edgemocap[{extra}]'"
        super().__init__(f"{what or package} needs the Python package '{package}': {hint}")
        self.package = package
        self.extra = extra


class SourceError(EdgemocapError):
    """A depth source cannot be opened or has gone away (no device, SDK missing, no libusb)."""


class TrackingError(EdgemocapError):
    """The tracker cannot run (e.g. a model file is missing or incompatible)."""
