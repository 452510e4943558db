"""The fault matrix (issue 8) as test infrastructure: the fault catalogue (``catalog``), ``usrobot`` run in-process
with its drivers recorded (``recorder``), and the runs, measurements and table (``matrix``).

``tests/test_fault_matrix.py`` and ``tests/test_signals_and_crashes.py`` assert on its rows; ``python
tools/fault_matrix.py --markdown docs/fault_matrix.md`` regenerates the table.
"""

from faults.catalog import (
    BY_NAME,
    CAMPAIGN_POSES,
    FAULTS,
    RIDE_THROUGH_AT_S,
    SERVO_FAULT_AT_S,
    Fault,
    base_config,
    campaign_block,
    can_robot_block,
    inject,
    use_can_arm,
)
from faults.matrix import (
    Row,
    campaign_fault_time,
    main,
    markdown,
    measure,
    read_samples,
    recovered_campaign,
    run_campaign,
    run_servo,
)
from faults.recorder import Event, Run, recorders, run_cli

__all__ = [
    "BY_NAME",
    "CAMPAIGN_POSES",
    "FAULTS",
    "RIDE_THROUGH_AT_S",
    "SERVO_FAULT_AT_S",
    "Event",
    "Fault",
    "Row",
    "Run",
    "base_config",
    "campaign_block",
    "campaign_fault_time",
    "can_robot_block",
    "inject",
    "main",
    "markdown",
    "measure",
    "read_samples",
    "recorders",
    "recovered_campaign",
    "run_campaign",
    "run_cli",
    "run_servo",
    "use_can_arm",
]
