"""The one exception type for bad scenario input."""

from __future__ import annotations


class ScenarioError(ValueError):
    """Input that cannot be read as a scenario.

    `where` names the file and/or field (e.g. ``scenario_x.parquet: column 'heading'``),
    `reason` says what is wrong with it. Both are kept so callers (CLI, server) can
    report them separately.
    """

    def __init__(self, where: str, reason: str, details: list[dict] | None = None):
        self.where = where
        self.reason = reason
        self.details = details or [{"loc": where, "msg": reason}]  # every problem found, for APIs
        super().__init__(f"{where}: {reason}")
