"""The check every gripper driver makes on connect: the configured opening fits the device's stroke."""

from __future__ import annotations

from cell.errors import ConfigError


def check_stroke(max_width: float, device: str, stroke: float) -> None:
    """``gripper.max_width`` must fit the device's stroke, or the planner would plan openings it cannot make."""
    if max_width > stroke + 1e-9:
        raise ConfigError(f"gripper.max_width {max_width:.3f} m is wider than the {device}'s {stroke:.3f} m "
                          f"stroke; set gripper.max_width <= {stroke:.3f}")
