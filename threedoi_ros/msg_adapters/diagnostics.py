"""The node's health as diagnostic_msgs/DiagnosticArray (for rqt_robot_monitor, /diagnostics)."""

from __future__ import annotations

from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue


def status_array(
    stamp: Any, name: str, hardware_id: str, level_ok: bool, message: str, values: dict[str, object]
) -> DiagnosticArray:
    status = DiagnosticStatus(
        level=DiagnosticStatus.OK if level_ok else DiagnosticStatus.WARN,
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
    )
    array = DiagnosticArray()
    array.header.stamp = stamp
    array.status = [status]
    return array
