"""Errors of the GNSS stage."""
from __future__ import annotations

from typing import TYPE_CHECKING

import pandas as pd

if TYPE_CHECKING:
    from .fixes import ReadReport


class GnssError(ValueError):
    """Unusable GNSS input; the message names the file (and the params key when relevant).

    ``report`` holds the :class:`ReadReport` when the error comes from a reader."""

    def __init__(self, message: str, report: "ReadReport | None" = None):
        super().__init__(message)
        self.report = report


class AssociationError(GnssError):
    """No track, or more than one track, of a clip is plausibly the GNSS vehicle."""

    def __init__(self, message: str, table: pd.DataFrame | None = None):
        super().__init__(message)
        self.table = table
