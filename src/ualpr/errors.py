"""The one exception type a user sees: the CLI prints its message on one line and exits with 2."""


class UalprError(Exception):
    """Bad input or configuration. The message names the file or option and what is wrong."""


class DataFormatError(UalprError):
    """A file on disk is not in the format it claims to be."""


class ConfigError(UalprError):
    """A configuration file or option is invalid."""
