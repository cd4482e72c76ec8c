"""Where a servo's serial link stands, and its health as diagnostics judge it (ROS-free).

`HardwareLink` fills a `LinkHealth`; `assess` turns one into a diagnostics level and message.
"""

from dataclasses import dataclass
import enum

from bowden_servo_ros.core.link.protocol import FaultFlags


class LinkState(enum.Enum):
    """Where the link stands."""

    CLOSED = 'closed'                      # not opened, or closed
    WAITING_FOR_PORT = 'waiting for port'  # the port failed; reopening with backoff
    HANDSHAKING = 'handshaking'            # port open, no session (HELLO, SET_CONFIG)
    CONNECTED = 'connected'                # session up, heater disabled
    ENABLED = 'enabled'                    # session up, heater enabled at the MCU
    FAILED = 'failed'                      # the reader thread stopped on an unexpected error


def fault_names(flags):
    """Return the names of the FaultFlags bits set in ``flags``, e.g. ``['POT_OPEN']``."""
    return [flag.name for flag in FaultFlags if flag and flags & flag]


@dataclass(frozen=True)
class LinkHealth:
    """A snapshot of the link's health, for diagnostics."""

    state: LinkState
    port: str
    firmware: str            # e.g. 'bsv-fw 3.0'; '' before the first handshake
    frame_rate: float        # Hz, FEEDBACK frames received over the last second
    feedback_frames: int
    lost_frames: int         # gaps in the MCU's sequence numbers
    crc_errors: int
    framing_errors: int
    format_errors: int
    mcu_rx_errors: int       # bad frames the MCU counted (wraps at 256)
    sessions: int            # handshakes completed
    reconnects: int          # sessions started again after a loss
    link_losses: int         # feedback timeouts
    port_failures: int       # the port failed (unplugged) and was reopened later
    mcu_resets: int
    watchdog_trips: int      # WATCHDOG_TRIPPED seen latched (during outages included)
    outage_watchdog_trips: int  # of which latched while the link was down (reconnect clears)
    stale_frames: int        # MCU frames whose sequence number was not newer: dropped
    stale_feedback: int      # FEEDBACK older than feedback_age by the MCU clock: dropped
    feedback_age: float      # s, age of the latest FEEDBACK taken (MCU clock)
    command_timeouts: int    # heater commands went stale while heating was allowed
    commands: int            # heater commands received
    command_age: float       # s since the last heater command (inf: none yet)
    latency_last: float      # s, SET_DUTY sent -> first FEEDBACK echoing its seq
    latency_median: float    # s, over the last LATENCY_WINDOW samples
    latency_p99: float       # s
    latency_max: float       # s
    latency_samples: int
    thermal_load: float      # fraction of the budget
    fault_flags: int         # latest MCU faults
    duty_applied: float
    duty_commanded: float
    supply_voltage: float    # V
    position: float          # rad
    heating_allowed: bool    # `enable` was called and not undone
    heater_enabled: bool     # heating allowed now (see ServoSample)
    last_error: str


def assess(health, config):
    """Return the diagnostics level ('ok', 'warn' or 'error') and message of a `LinkHealth`."""
    faults = health.fault_flags & ~int(FaultFlags.DUTY_CAPPED)
    if health.state in (LinkState.WAITING_FOR_PORT, LinkState.HANDSHAKING, LinkState.FAILED):
        return 'error', f'link {health.state.value}: heater off'
    if faults:
        return 'error', 'MCU faults: ' + ', '.join(fault_names(faults)) + ': heater off'
    if not config.calibration.is_calibrated:
        return 'warn', 'not calibrated: will not activate'
    if not config.position_min <= health.position <= config.position_max:
        return 'warn', (f'angle {health.position:.3f} rad outside the limits: check the '
                        'calibration')
    if health.fault_flags & FaultFlags.DUTY_CAPPED:
        return 'warn', 'duty capped at the MCU duty_max'
    if health.heating_allowed and health.command_age > config.command_timeout:
        return 'ok', f'link {health.state.value}, no fresh heater command: heater off'
    return 'ok', f'link {health.state.value}'
