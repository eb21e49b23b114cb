"""Waypoints -> control: LMDrive's two PID controllers, mapped to highway-env's continuous action."""

from .pid import PID, ControllerConfig, PIDGains, WaypointController, control_to_action

__all__ = ["PID", "ControllerConfig", "PIDGains", "WaypointController", "control_to_action"]
