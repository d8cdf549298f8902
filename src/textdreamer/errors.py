"""User-facing errors: one line naming the file and key; the CLI turns them into exit code 2."""


class TextdreamerError(Exception):
    """Base class for errors that the CLI reports as one line and exit code 2."""


class DataError(TextdreamerError):
    """Bad input data. The message names the file and the key (``file: key: what is wrong``)."""

    def __init__(self, file, key, what: str):
        self.file, self.key, self.what = str(file), key, what
        where = f"{self.file}: {key}" if key not in (None, "") else self.file
        super().__init__(f"{where}: {what}")


class ConfigError(TextdreamerError):
    """Bad configuration or command-line arguments."""
