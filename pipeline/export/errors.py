"""The export package's root exception and the problem records its checks return."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


class ExportError(ValueError):
    """An export input is malformed, or a written file failed its checks."""


@dataclass(frozen=True)
class Problem:
    """One finding of :func:`pipeline.export.validate_usd`.

    ``source`` says which checker found it: ``"dm4d"`` (our own layout checks) or
    ``"usdValidation"`` (a validator registered with OpenUSD's UsdValidation).
    """

    severity: Literal["error", "warning"]
    code: str
    message: str
    site: str = ""
    source: Literal["dm4d", "usdValidation"] = "dm4d"

    def __str__(self) -> str:
        where = f" at {self.site}" if self.site else ""
        return f"[{self.severity}] {self.source}:{self.code}{where}: {self.message}"
