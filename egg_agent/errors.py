"""User-facing errors: the CLI prints ``str(err)`` as one line on stderr and exits with status 2."""


class EggError(Exception):
    """Bad input or bad configuration. The message names the file/field, what was expected and found."""

    exit_code = 2


class ConfigError(EggError):
    pass


class DataError(EggError):
    pass
