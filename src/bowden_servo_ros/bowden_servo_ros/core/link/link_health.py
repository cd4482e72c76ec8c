"""Where a servo's serial link stands, and its health as diagnostics judge it (ROS-free).

`HardwareLink` fills a `LinkHealth` (the board's link, with a `ChannelHealth` per heater
channel); `assess` turns one into a diagnostics level and message, `assess_channel` one
channel (one joint) of it.
"""

from dataclasses import dataclass
import enum
import math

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
class ChannelHealth:
    """A snapshot of one heater channel (one joint) of the board."""

    index: int               # channel on the MCU
    joint: str               # '' in the single-joint form
    fault_flags: int         # the channel's latest MCU faults
    thermal_load: float      # fraction of the channel's budget
    duty_applied: float
    duty_commanded: float
    pot_counts: int
    position: float          # rad
    heater_enabled: bool     # heating allowed now on this channel
    commands: int            # heater commands received for it
    command_timeouts: int
    command_age: float       # s since its last heater command (inf: none yet)
    watchdog_trips: int      # its WATCHDOG_TRIPPED seen latched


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
    fec_corrected: int = 0   # FEEDBACK_N frames delivered after Reed-Solomon correction
    mcu_channels: int = 0    # heater channels of the board (HELLO_ACK; 0 before it)
    channels: tuple = ()     # ChannelHealth per channel the host drives


def assess(health, config, board_only=False):
    """Return the diagnostics level ('ok', 'warn' or 'error') and message of a `LinkHealth`.

    ``board_only``: the link alone, as a board of several joints reports it beside one status
    per joint (`assess_channel`); otherwise the link and its one channel.
    """
    faults = health.fault_flags & ~int(FaultFlags.DUTY_CAPPED)
    if health.state in (LinkState.WAITING_FOR_PORT, LinkState.HANDSHAKING, LinkState.FAILED):
        return 'error', f'link {health.state.value}: heater off'
    if board_only:
        cut = [c.joint for c in health.channels
               if c.fault_flags & ~int(FaultFlags.DUTY_CAPPED)]
        if cut:
            return 'warn', f'link {health.state.value}; channels cut by faults: ' + ', '.join(cut)
        return 'ok', f'link {health.state.value}'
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


def assess_channel(channel, config, health):
    """The diagnostics level and message of one channel (a `ChannelHealth`) of ``health``.

    ``config`` is the channel's `ChannelConfig`. The link's own trouble (no session) is every
    channel's; a channel's faults are its own and cut only it.
    """
    if health.state in (LinkState.WAITING_FOR_PORT, LinkState.HANDSHAKING, LinkState.FAILED):
        return 'error', f'link {health.state.value}: heater off'
    faults = channel.fault_flags & ~int(FaultFlags.DUTY_CAPPED)
    if faults:
        return 'error', ('MCU faults: ' + ', '.join(fault_names(faults))
                         + ': this channel\'s heater off')
    if not config.calibration.is_calibrated:
        return 'warn', 'not calibrated: will not activate'
    if not (math.isnan(channel.position)
            or config.position_min <= channel.position <= config.position_max):
        return 'warn', (f'angle {channel.position:.3f} rad outside the limits: check the '
                        'calibration')
    if channel.fault_flags & FaultFlags.DUTY_CAPPED:
        return 'warn', 'duty capped at the MCU duty_max'
    if health.heating_allowed and channel.command_age > config.command_timeout:
        return 'ok', f'link {health.state.value}, no fresh heater command: heater off'
    return 'ok', f'link {health.state.value}'
