"""CiA 402 (drives and motion control) and the CiA 301 facts it relies on, in one place.

Used by the ``canopen402`` driver (master side) and by the simulated drives (``usrobot.sim.can_drives``): power
states and statusword patterns, controlwords and the drive's state machine, object indices, option codes,
SI unit codes (CiA DR-303-2 as 0x60A8-0x60AA use them), EMCY severity, the object dictionary of a standard
velocity drive, and the canopen network both sides send their frames through (``FrameNetwork``). Hardware-free:
it opens no bus.
"""

from __future__ import annotations

import functools
import struct
from copy import deepcopy
from typing import Any

import can
import canopen
from canopen import objectdictionary as odl


class Frame(can.Message):
    """A CAN frame whose deep copy copies its fields, not ``copy.deepcopy`` of its data.

    python-can's virtual bus deep-copies every frame for every other bus on the channel, and the generic deep copy of
    the data bytearray costs eight times the frame itself. The copy is the plain ``can.Message`` python-can's own
    would be."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        channel = self.channel if isinstance(self.channel, str | int | None) else deepcopy(self.channel, memo)
        return can.Message(
            timestamp=self.timestamp,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame,
            channel=channel,
            dlc=self.dlc,
            data=bytearray(self.data),
            is_fd=self.is_fd,
            is_rx=self.is_rx,
            bitrate_switch=self.bitrate_switch,
            error_state_indicator=self.error_state_indicator,
        )


class FrameNetwork(canopen.Network):
    """canopen's network, sending ``Frame``s.

    canopen's ``send_message``, which its docs invite to override for another backend, with the frame class
    changed: on any interface a ``Frame`` is just a ``can.Message``."""

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if not self.bus:
            raise RuntimeError("Not connected to CAN bus")
        msg = Frame(is_extended_id=can_id > 0x7FF, arbitration_id=can_id, data=data, is_remote_frame=remote)
        with self.send_lock:
            self.bus.send(msg)
        self.check()


# -- object indices --------------------------------------------------------------------------------------
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
CONSUMER_HEARTBEAT_TIME = 0x1016
PRODUCER_HEARTBEAT_TIME = 0x1017
RPDO_COMMUNICATION, RPDO_MAPPING = 0x1400, 0x1600
TPDO_COMMUNICATION, TPDO_MAPPING = 0x1800, 0x1A00
ABORT_CONNECTION_OPTION = 0x6007
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
SOFTWARE_POSITION_LIMIT = 0x607D
PROFILE_ACCELERATION = 0x6083
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
POSITION_ENCODER_RESOLUTION = 0x608F
SI_UNIT_POSITION = 0x60A8
SI_UNIT_VELOCITY = 0x60A9
SI_UNIT_ACCELERATION = 0x60AA
INTERPOLATION_TIME_PERIOD = 0x60C2
TARGET_VELOCITY = 0x60FF
SUPPORTED_DRIVE_MODES = 0x6502

#: 0x1000 low word of a CiA 402 device
DEVICE_PROFILE_402 = 402
#: 0x1000 of a CiA 402 servo drive
DEVICE_TYPE_402_SERVO = 0x00020192
PROFILE_VELOCITY, CYCLIC_SYNCHRONOUS_VELOCITY = 3, 9

# -- CiA 301 ---------------------------------------------------------------------------------------------
PDO_INVALID = 1 << 31  #: COB-ID bit 31: the PDO does not exist / is not valid
RTR_NOT_ALLOWED = 1 << 30  #: TPDO COB-ID bit 30: no remote transmission request
NMT_OPERATIONAL, NMT_STOPPED, NMT_PRE_OPERATIONAL = 5, 4, 0x7F
SYNC_COB_ID = 0x80
#: the process data the canopen402 master maps, PDO 1 each way: RPDO1 = controlword (U16) + target velocity (I32),
#: TPDO1 = statusword (U16) + position actual (I32); both frames are ``PDO1_LAYOUT`` (CAN data is little-endian)
RPDO1_OBJECTS = (0x6040, 0x60FF)
TPDO1_OBJECTS = (0x6041, 0x6064)
PDO1_LAYOUT = struct.Struct("<Hi")
SYNCHRONOUS_ACYCLIC, SYNCHRONOUS_EVERY_SYNC, SYNCHRONOUS_MAX = 0, 1, 240
#: SDO abort codes
ABORT_OBJECT_DOES_NOT_EXIST = 0x06020000
ABORT_SUBINDEX_DOES_NOT_EXIST = 0x06090011
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022
#: error register bits (0x1001, and byte 2 of every EMCY)
ERR_GENERIC, ERR_CURRENT, ERR_VOLTAGE, ERR_TEMPERATURE, ERR_COMMUNICATION = 0x01, 0x02, 0x04, 0x08, 0x10
#: EMCY error codes
EMCY_RESET = 0x0000
EMCY_HEARTBEAT_ERROR = 0x8130  #: life guard or heartbeat error (a consumer timed out)


def heartbeat_consumer_entry(producer_id: int, time_ms: int) -> int:
    """A 0x1016 sub-entry: monitor node ``producer_id``'s heartbeat with ``time_ms`` (0 disables)."""
    return (producer_id & 0x7F) << 16 | (time_ms & 0xFFFF)


def decode_heartbeat_consumer_entry(value: int) -> tuple[int, int]:
    """``(producer node id, time ms)`` of a 0x1016 sub-entry."""
    return (value >> 16) & 0x7F, value & 0xFFFF


def emcy_is_error(code: int, register: int) -> bool:
    """Whether an EMCY reports an error (the device is faulted or must not go on) rather than a warning.

    CiA 301: error register bit 0 (generic error) is set whenever any error is present; a heartbeat or life-guard
    error (0x8130) means the device lost its master and reacts (0x6007) whatever its register says. An EMCY
    with bit 0 clear (e.g. a temperature warning, register 0x08) is a warning; 0x00xx is the error reset."""
    if code & 0xFF00 == EMCY_RESET:
        return False
    return bool(register & ERR_GENERIC) or code == EMCY_HEARTBEAT_ERROR


# -- power states ----------------------------------------------------------------------------------------
NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

#: (state, mask, value) of the statusword bits 0-3, 5, 6 (ready, switched on, operation enabled, fault,
#: quick stop (active low), switch on disabled)
STATUS_PATTERNS: tuple[tuple[str, int, int], ...] = (
    (NOT_READY, 0x4F, 0x00),
    (SWITCH_ON_DISABLED, 0x4F, 0x40),
    (READY_TO_SWITCH_ON, 0x6F, 0x21),
    (SWITCHED_ON, 0x6F, 0x23),
    (OPERATION_ENABLED, 0x6F, 0x27),
    (QUICK_STOP_ACTIVE, 0x6F, 0x07),
    (FAULT_REACTION_ACTIVE, 0x4F, 0x0F),
    (FAULT, 0x4F, 0x08),
)
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  #: clear while a quick stop is active
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11


def decode_statusword(sw: int) -> str:
    """CiA 402 power state named by a statusword (``"UNKNOWN"`` if no pattern matches)."""
    for state, mask, value in STATUS_PATTERNS:
        if sw & mask == value:
            return state
    return "UNKNOWN"


#: bit 5 is "don't care" in these states' patterns; a drive shows it set (no quick stop)
_QUICK_STOP_BIT_SHOWN = (SWITCH_ON_DISABLED, NOT_READY, FAULT)
_STATE_BITS = {s: v | (SW_QUICK_STOP if s in _QUICK_STOP_BIT_SHOWN else 0) for s, _, v in STATUS_PATTERNS}


def statusword_bits(state: str) -> int:
    """The state bits (0-3, 5, 6) a drive in ``state`` shows; the quick-stop bit is set outside quick stop."""
    return _STATE_BITS[state]


# -- controlwords ----------------------------------------------------------------------------------------
SHUTDOWN = 0x06
SWITCH_ON = 0x07
ENABLE_OPERATION = 0x0F
DISABLE_VOLTAGE = 0x00
QUICK_STOP = 0x02
FAULT_RESET = 0x80

#: 0x605A quick stop option codes: 0 disable drive function (the joint coasts), 1 / 2 slow down on the slow-down /
#: quick-stop ramp then switch on disabled, 3 / 4 on the current / voltage limit then switch on disabled,
#: 5-8 the same ramps but stay in QUICK STOP ACTIVE (powered standstill)
QUICK_STOP_OPTIONS = range(0, 9)
#: 0x6007 abort connection option codes (reaction to a heartbeat / life-guard error, bus-off, NMT stop)
ABORT_NO_ACTION, ABORT_FAULT, ABORT_DISABLE_VOLTAGE, ABORT_QUICK_STOP = 0, 1, 2, 3


def next_controlword(state: str, last_cw: int) -> int | None:
    """Controlword that moves a drive one step towards OPERATION ENABLED (None once there).

    Fault reset acts on a rising edge of bit 7, so it alternates 0x80 and 0x00 until the fault clears.
    """
    if state == OPERATION_ENABLED:
        return None
    if state == FAULT:
        return DISABLE_VOLTAGE if last_cw & FAULT_RESET else FAULT_RESET
    return {SWITCH_ON_DISABLED: SHUTDOWN, READY_TO_SWITCH_ON: SWITCH_ON, SWITCHED_ON: ENABLE_OPERATION}.get(
        state, DISABLE_VOLTAGE
    )


def command_of(cw: int) -> str:
    """The CiA 402 device-control command a controlword gives (bits 0-3; the five are mutually exclusive)."""
    if not cw & 0x02:
        return "disable_voltage"
    if not cw & 0x04:
        return "quick_stop"
    if not cw & 0x01:
        return "shutdown"
    return "enable_operation" if cw & 0x08 else "switch_on"


#: state -> command -> next state (CiA 402 transitions 2-12, 15 and 16 as a table; a command not listed keeps the
#: state). The quick stop of OPERATION ENABLED and the return from QUICK STOP ACTIVE depend on 0x605A: see
#: ``drive_transition``.
_TRANSITIONS: dict[str, dict[str, str]] = {
    SWITCH_ON_DISABLED: {"shutdown": READY_TO_SWITCH_ON},
    READY_TO_SWITCH_ON: {
        "switch_on": SWITCHED_ON,
        "enable_operation": OPERATION_ENABLED,  # transitions 3 + 4
        "disable_voltage": SWITCH_ON_DISABLED,
        "quick_stop": SWITCH_ON_DISABLED,
    },
    SWITCHED_ON: {
        "enable_operation": OPERATION_ENABLED,
        "shutdown": READY_TO_SWITCH_ON,
        "disable_voltage": SWITCH_ON_DISABLED,
        "quick_stop": SWITCH_ON_DISABLED,
    },
    OPERATION_ENABLED: {
        "switch_on": SWITCHED_ON,
        "shutdown": READY_TO_SWITCH_ON,
        "disable_voltage": SWITCH_ON_DISABLED,
        "quick_stop": QUICK_STOP_ACTIVE,
    },
    QUICK_STOP_ACTIVE: {"disable_voltage": SWITCH_ON_DISABLED, "enable_operation": OPERATION_ENABLED},
}


def drive_transition(state: str, cw: int, prev_cw: int, quick_stop_option: int, fault_present: bool) -> str:
    """The drive's state after controlword ``cw`` (CiA 402 transitions 2-12, 15, 16).

    The previous controlword ``prev_cw`` gives the fault-reset edge. Automatic transitions (0, 1, 13, 14, the end of
    a quick stop) are the drive's own."""
    if state == FAULT:
        return SWITCH_ON_DISABLED if cw & FAULT_RESET and not prev_cw & FAULT_RESET and not fault_present else FAULT
    if cw & FAULT_RESET or state in (FAULT_REACTION_ACTIVE, NOT_READY):
        return state
    command = command_of(cw)
    nxt = _TRANSITIONS.get(state, {}).get(command, state)
    if state == OPERATION_ENABLED and command == "quick_stop" and quick_stop_option == 0:
        return SWITCH_ON_DISABLED  # option 0: disable the drive function at once
    if state == QUICK_STOP_ACTIVE and command == "enable_operation" and quick_stop_option < 5:
        return state  # transition 16 only with the options that stay in QUICK STOP ACTIVE (5-8)
    return nxt


# -- SI units (CiA DR-303-2 as 0x60A8-0x60AA use them: prefix exponent, numerator, denominator, 0) -----------
UNIT_INCREMENTS = 0xB5
UNIT_REVOLUTIONS = 0xB4
PER_SECOND, PER_MINUTE, PER_SECOND_SQUARED = 0x03, 0x47, 0x57
#: the velocity units the driver converts to: name -> (numerator, denominator)
VELOCITY_UNITS: dict[str, tuple[int, int]] = {
    "counts_per_s": (UNIT_INCREMENTS, PER_SECOND),
    "rpm": (UNIT_REVOLUTIONS, PER_MINUTE),
    "rev_per_s": (UNIT_REVOLUTIONS, PER_SECOND),
}


def si_unit_code(exponent: int, numerator: int, denominator: int) -> int:
    """UNSIGNED32 of an SI unit object: 10^``exponent`` ``numerator`` / ``denominator``."""
    return (exponent & 0xFF) << 24 | numerator << 16 | denominator << 8


def decode_si_unit(code: int) -> tuple[int, int, int]:
    """``(exponent, numerator, denominator)`` of an SI unit object."""
    exp = (code >> 24) & 0xFF
    return exp - 256 if exp >= 128 else exp, (code >> 16) & 0xFF, (code >> 8) & 0xFF


def velocity_unit_code(unit: str, exponent: int = 0) -> int:
    """0x60A9 of a named velocity unit (e.g. ``rpm`` with exponent -3: 0.001 rpm)."""
    num, den = VELOCITY_UNITS[unit]
    return si_unit_code(exponent, num, den)


def velocity_unit_name(code: int) -> str:
    """A readable name of a 0x60A9 value, e.g. ``"1e-3 rpm"``, or its hex when unknown."""
    exp, num, den = decode_si_unit(code)
    for name, nd in VELOCITY_UNITS.items():
        if nd == (num, den) and not code & 0xFF:
            return name if exp == 0 else f"1e{exp} {name}"
    return f"0x{code:08X}"


def acceleration_unit_code(unit: str, exponent: int = 0) -> int | None:
    """0x60AA that matches a velocity unit per second, where DR-303-2 has one.

    None for rpm: drives that use rpm/s encode it each their own way."""
    num, den = VELOCITY_UNITS[unit]
    return si_unit_code(exponent, num, PER_SECOND_SQUARED) if den == PER_SECOND else None


def velocity_units_per_count_s(unit: str, exponent: int, counts_per_rev: float) -> float:
    """How many drive velocity units one encoder count per second is (accelerations: the same per second)."""
    num, den = VELOCITY_UNITS[unit]
    per_count_s = 1.0 if num == UNIT_INCREMENTS else 1.0 / counts_per_rev
    if den == PER_MINUTE:
        per_count_s *= 60.0
    return per_count_s * 10.0 ** (-exponent)


POSITION_UNIT_INCREMENTS = si_unit_code(0, UNIT_INCREMENTS, 0)


# -- object dictionary -----------------------------------------------------------------------------------
def _var(
    name: str, index: int, subindex: int, data_type: int, access: str = "rw", default: int = 0, pdo: bool = False
) -> odl.ODVariable:
    v = odl.ODVariable(name, index, subindex)
    v.data_type = data_type
    v.access_type = access
    v.default = default
    v.pdo_mappable = pdo
    return v


def _pdo_records(od: canopen.ObjectDictionary, node_id: int, pdos: int) -> None:
    u8, u16, u32 = odl.UNSIGNED8, odl.UNSIGNED16, odl.UNSIGNED32
    for k in range(pdos):
        for base, tx, mapping in ((RPDO_COMMUNICATION, False, RPDO_MAPPING), (TPDO_COMMUNICATION, True, TPDO_MAPPING)):
            com = odl.ODRecord(f"{'T' if tx else 'R'}PDO{k + 1} communication parameter", base + k)
            com.add_member(_var("Highest sub-index", base + k, 0, u8, "ro", 5 if tx else 2))
            cob = (0x180 if tx else 0x200) + 0x100 * k + node_id
            com.add_member(_var("COB-ID", base + k, 1, u32, "rw", cob | PDO_INVALID))
            com.add_member(_var("Transmission type", base + k, 2, u8, "rw", 255))
            if tx:
                com.add_member(_var("Inhibit time", base + k, 3, u16))
                com.add_member(_var("Event timer", base + k, 5, u16))
            od.add_object(com)
            m = odl.ODRecord(f"{'T' if tx else 'R'}PDO{k + 1} mapping parameter", mapping + k)
            m.add_member(_var("Number of mapped objects", mapping + k, 0, u8))
            for s in range(1, 9):
                m.add_member(_var(f"Mapped object {s}", mapping + k, s, u32))
            od.add_object(m)


def object_dictionary(
    node_id: int,
    pdos: int = 4,
    si_units: tuple[int, int, int | None] | None = None,
    counts_per_rev: int | None = None,
) -> canopen.ObjectDictionary:
    """Object dictionary of a CiA 402 velocity drive.

    The communication objects (0x1000-0x1A0x, ``pdos`` PDO pairs) and the drive objects usrobot uses; with
    ``si_units`` = (0x60A8, 0x60A9, 0x60AA or None) the unit objects, with ``counts_per_rev`` 0x608F. The driver
    takes the default one as the description of a standard drive; a simulated drive builds its own."""
    od = canopen.ObjectDictionary()
    u8, u16, u32 = odl.UNSIGNED8, odl.UNSIGNED16, odl.UNSIGNED32
    i8, i16, i32 = odl.INTEGER8, odl.INTEGER16, odl.INTEGER32
    od.add_object(_var("Device type", DEVICE_TYPE, 0, u32, "ro", DEVICE_TYPE_402_SERVO))
    od.add_object(_var("Error register", ERROR_REGISTER, 0, u8, "ro"))
    hb = odl.ODRecord("Consumer heartbeat time", CONSUMER_HEARTBEAT_TIME)
    hb.add_member(_var("Highest sub-index", CONSUMER_HEARTBEAT_TIME, 0, u8, "ro", 1))
    hb.add_member(_var("Consumer heartbeat time 1", CONSUMER_HEARTBEAT_TIME, 1, u32))
    od.add_object(hb)
    od.add_object(_var("Producer heartbeat time", PRODUCER_HEARTBEAT_TIME, 0, u16))
    _pdo_records(od, node_id, pdos)
    od.add_object(_var("Abort connection option code", ABORT_CONNECTION_OPTION, 0, i16, "rw", ABORT_FAULT))
    od.add_object(_var("Error code", ERROR_CODE, 0, u16, "ro", pdo=True))
    od.add_object(_var("Controlword", CONTROLWORD, 0, u16, pdo=True))
    od.add_object(_var("Statusword", STATUSWORD, 0, u16, "ro", pdo=True))
    od.add_object(_var("Quick stop option code", QUICK_STOP_OPTION, 0, i16, "rw", 2))
    od.add_object(_var("Modes of operation", MODES_OF_OPERATION, 0, i8, pdo=True))
    od.add_object(_var("Modes of operation display", MODES_OF_OPERATION_DISPLAY, 0, i8, "ro", pdo=True))
    od.add_object(_var("Position actual value", POSITION_ACTUAL, 0, i32, "ro", pdo=True))
    od.add_object(_var("Velocity actual value", VELOCITY_ACTUAL, 0, i32, "ro", pdo=True))
    lim = odl.ODRecord("Software position limit", SOFTWARE_POSITION_LIMIT)
    lim.add_member(_var("Highest sub-index", SOFTWARE_POSITION_LIMIT, 0, u8, "ro", 2))
    lim.add_member(_var("Min position limit", SOFTWARE_POSITION_LIMIT, 1, i32, "rw", -(2**31)))
    lim.add_member(_var("Max position limit", SOFTWARE_POSITION_LIMIT, 2, i32, "rw", 2**31 - 1))
    od.add_object(lim)
    od.add_object(_var("Profile acceleration", PROFILE_ACCELERATION, 0, u32, "rw", 10_000_000))
    od.add_object(_var("Profile deceleration", PROFILE_DECELERATION, 0, u32, "rw", 10_000_000))
    od.add_object(_var("Quick stop deceleration", QUICK_STOP_DECELERATION, 0, u32, "rw", 50_000_000))
    if counts_per_rev is not None:
        res = odl.ODRecord("Position encoder resolution", POSITION_ENCODER_RESOLUTION)
        res.add_member(_var("Highest sub-index", POSITION_ENCODER_RESOLUTION, 0, u8, "ro", 2))
        res.add_member(_var("Encoder increments", POSITION_ENCODER_RESOLUTION, 1, u32, "ro", counts_per_rev))
        res.add_member(_var("Motor revolutions", POSITION_ENCODER_RESOLUTION, 2, u32, "ro", 1))
        od.add_object(res)
    if si_units is not None:
        for index, name, code in zip(
            (SI_UNIT_POSITION, SI_UNIT_VELOCITY, SI_UNIT_ACCELERATION), ("position", "velocity", "acceleration"),
            si_units, strict=True,
        ):  # fmt: skip
            if code is not None:
                od.add_object(_var(f"SI unit {name}", index, 0, u32, "ro", code))
    ip = odl.ODRecord("Interpolation time period", INTERPOLATION_TIME_PERIOD)
    ip.add_member(_var("Highest sub-index", INTERPOLATION_TIME_PERIOD, 0, u8, "ro", 2))
    ip.add_member(_var("Interpolation time period value", INTERPOLATION_TIME_PERIOD, 1, u8, "rw", 1))
    ip.add_member(_var("Interpolation time index", INTERPOLATION_TIME_PERIOD, 2, i8, "rw", -3))
    od.add_object(ip)
    od.add_object(_var("Target velocity", TARGET_VELOCITY, 0, i32, pdo=True))
    od.add_object(_var("Supported drive modes", SUPPORTED_DRIVE_MODES, 0, u32, "ro", (1 << 2) | (1 << 8)))
    return od


#: ``object_dictionary`` built once per argument set and then shared, for a node to describe itself with. A
#: canopen node only reads its dictionary (the values it is given or serves live in the node: a ``LocalNode``'s
#: data store, a ``RemoteNode``'s SDO answers), so the nodes with the same id and description (one per run or
#: test) can read the same one: building it is most of the cost of a node and of the garbage a closed network
#: leaves. Never modify the result; ``object_dictionary`` gives a fresh one.
shared_object_dictionary = functools.cache(object_dictionary)
