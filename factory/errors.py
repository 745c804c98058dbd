"""The project's exception tree."""

from __future__ import annotations


class FactoryError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(FactoryError):
    """A configuration or input file is wrong; the message names file, field and value."""

    def __init__(self, source: str, field: str, message: str) -> None:
        self.source = source
        self.field = field
        super().__init__(f"{source}: {field}: {message}")


class AssetError(FactoryError):
    """A mesh cannot be used: missing, empty, non-finite or absurdly scaled."""


class DecodeError(FactoryError):
    """A wire payload could not be decoded into the expected message."""


class Retry(FactoryError):
    """Raised by a handler to ask for another attempt after `delay_s`."""

    def __init__(self, message: str, delay_s: float | None = None) -> None:
        self.delay_s = delay_s
        super().__init__(message)


class Fatal(FactoryError):
    """Raised by a handler: the job can never succeed; fail it without retrying."""
