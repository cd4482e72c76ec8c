"""Every conversion between ROS messages and the core's plain values lives here."""

from array import array
import collections
import math
import struct

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import ControllerState, HeaterCommand, ServoEstimate, ServoState
from bowden_servo_msgs.msg import ControllerStateArray, HeaterCommandArray, PlantTruth, \
    PlantTruthArray, ServoStateArray

from bowden_servo_ros.core.errors import BowdenServoError, CommandError


def time_to_ns(stamp):
    """builtin_interfaces/Time -> int nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def stamp_to_ns(stamp, topic):
    """A message's header stamp -> int nanoseconds; CommandError naming ``topic`` unless it is a
    time (sec >= 0, nanosec < 1e9, as builtin_interfaces/Time documents)."""
    if stamp.sec < 0:
        raise CommandError(topic, f'header.stamp.sec {stamp.sec} is negative')
    if not stamp.nanosec < 1_000_000_000:
        raise CommandError(topic, f'header.stamp.nanosec {stamp.nanosec} is not below 1e9')
    return time_to_ns(stamp)


def time_from_ns(nanoseconds):
    """int nanoseconds -> builtin_interfaces/Time (negative times clamp to 0)."""
    nanoseconds = max(0, int(nanoseconds))
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def time_to_seconds(stamp):
    """builtin_interfaces/Time -> float seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def joint_state_to_ros(joint_name, stamp_ns, position, velocity, effort=None):
    """One joint's angle (rad) and velocity (rad/s) -> sensor_msgs/JointState."""
    msg = JointState()
    msg.header.stamp = time_from_ns(stamp_ns)
    msg.name = [joint_name]
    msg.position = [float(position)]
    msg.velocity = [float(velocity)]
    msg.effort = [] if effort is None else [float(effort)]
    return msg


def joint_position_from_ros(msg, joint_name, topic='joint_command'):
    """The position (rad) of ``joint_name`` in a JointState; CommandError naming ``topic``
    (the topic it came on) if it has none, names the joint twice, or is malformed.

    The arrays must be as long as ``name`` (position) or empty (velocity, effort), as
    sensor_msgs/JointState documents.
    """
    names = list(msg.name)
    count = names.count(joint_name)
    if not count:
        raise CommandError(topic, f'has no entry named {joint_name!r} (names: {names})')
    if count > 1:
        raise CommandError(topic, f'names {joint_name!r} {count} times: which is meant?')
    if len(msg.position) != len(names):
        raise CommandError(topic, f'has {len(names)} names but {len(msg.position)} positions')
    for field in ('velocity', 'effort'):
        n = len(getattr(msg, field))
        if n not in (0, len(names)):
            raise CommandError(topic, f'has {len(names)} names but {n} {field} values')
    position = float(msg.position[names.index(joint_name)])
    if not math.isfinite(position):
        raise CommandError(topic, f'position {position} is not finite')
    return position


def joint_velocity_from_ros(msg, joint_name):
    """The velocity (rad/s) of ``joint_name``, or None when the message carries none."""
    if joint_name not in msg.name or len(msg.velocity) != len(msg.name):
        return None
    return float(msg.velocity[list(msg.name).index(joint_name)])


def heater_command_to_ros(stamp_ns, duty, source_stamp_ns=0):
    """A duty in [0, 1] -> bowden_servo_msgs/HeaterCommand."""
    msg = HeaterCommand()
    msg.header.stamp = time_from_ns(stamp_ns)
    msg.duty = float(duty)
    msg.source_stamp = time_from_ns(source_stamp_ns)
    return msg


def heater_duty_from_ros(msg):
    """The duty of a HeaterCommand; CommandError unless it is finite and in [0, 1] and both
    stamps are times (a malformed message is no command, whatever its duty)."""
    stamp_to_ns(msg.header.stamp, 'heater command')
    _check_source_stamp(msg.source_stamp)
    duty = msg.duty
    if not (math.isfinite(duty) and 0.0 <= duty <= 1.0):
        raise CommandError('heater command', f'duty {duty} is not in [0, 1]')
    return duty


def _check_source_stamp(stamp):
    try:
        stamp_to_ns(stamp, 'heater command')
    except CommandError as error:
        raise CommandError('heater command', error.reason.replace('header.stamp',
                                                                    'source_stamp')) from None


def controller_state_to_ros(joint_name, algorithm, stamp_ns, mode, position, output,
                            reference):
    """A controller step -> bowden_servo_msgs/ControllerState.

    ``output`` is the core's ControlOutput, or None when the law did not run (duty 0); then
    the error terms are NaN and ``reference`` may be NaN too.
    """
    msg = ControllerState(joint_name=joint_name, algorithm=algorithm, mode=mode,
                          position=float(position))
    msg.header.stamp = time_from_ns(stamp_ns)
    if output is None:
        msg.reference = float(reference)
        msg.error = msg.error_rate = msg.error_acceleration = math.nan
        msg.sliding_variable = math.nan
        msg.duty, msg.saturated = 0.0, False
    else:
        msg.reference = output.reference
        msg.error = output.error
        msg.error_rate = output.error_rate
        msg.error_acceleration = output.error_acceleration
        msg.sliding_variable = output.sliding_variable
        msg.duty = output.duty
        msg.saturated = output.saturated
    return msg


def heater_duty_or_off(msg, logger):
    """The duty of a HeaterCommand, or 0 (heater off) with a throttled warning if it is bad.

    Returns ``(duty, refused)``.
    """
    try:
        return heater_duty_from_ros(msg), False
    except CommandError as error:
        logger.warn(f'{error}; heater off', throttle_duration_sec=1.0)
        return 0.0, True


def diagnostic_status(name, hardware_id, level, message, values):
    """A DiagnosticStatus with ``values`` ({key: value}) as strings."""
    status = DiagnosticStatus()
    status.name = name
    status.hardware_id = hardware_id
    status.level = level
    status.message = message
    status.values = [KeyValue(key=str(k), value=_format(v)) for k, v in values.items()]
    return status


def _format(value):
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)


def servo_sample_to_ros(joint_name, stamp_ns, sample, command_latency=math.nan):
    """Convert a `core.link.hardware_link.ServoSample` to bowden_servo_msgs/ServoState.

    ``command_latency``: s, see ServoState.msg (the link does not know the ROS side of it).
    """
    msg = ServoState(joint_name=joint_name, potentiometer_counts=int(sample.pot_counts),
                     potentiometer_full_scale=int(sample.pot_full_scale),
                     position=float(sample.position), duty_applied=float(sample.duty_applied),
                     duty_commanded=float(sample.duty_commanded),
                     supply_voltage=float(sample.supply_voltage),
                     heater_enabled=bool(sample.heater_enabled),
                     fault_flags=int(sample.fault_flags), command_latency=float(command_latency))
    msg.header.stamp = time_from_ns(stamp_ns)
    return msg


def servo_estimate_to_ros(joint_name, stamp, estimate):
    """Convert a `core.model.estimator.Estimate` to bowden_servo_msgs/ServoEstimate stamped
    ``stamp`` (a builtin_interfaces/Time: the joint_states sample it estimates)."""
    e = estimate
    msg = ServoEstimate(
        joint_name=joint_name, wire_temperature=float(e.temperature),
        wire_temperature_variance=float(e.temperature_variance),
        tube_temperature=float(e.tube_temperature),
        tube_temperature_variance=float(e.tube_temperature_variance),
        martensite_fraction=float(e.martensite_fraction),
        martensite_fraction_variance=float(e.martensite_fraction_variance),
        branch=int(e.branch), branch_slope=float(e.branch_slope),
        heating_power=float(e.heating_power))
    msg.header.stamp = stamp
    return msg


def link_health_values(health):
    """Return a `core.link.link_health.LinkHealth` as DiagnosticStatus values, units in keys."""
    from bowden_servo_ros.core.link.link_health import fault_names
    ms = 1e3
    return {
        'link state': health.state.value,
        'port': health.port,
        'firmware': health.firmware,
        'feedback rate (Hz)': health.frame_rate,
        'feedback frames': health.feedback_frames,
        'lost frames': health.lost_frames,
        'CRC errors': health.crc_errors,
        'framing errors': health.framing_errors,
        'format errors': health.format_errors,
        'MCU rx errors': health.mcu_rx_errors,
        'sessions': health.sessions,
        'reconnects': health.reconnects,
        'link losses (feedback timeouts)': health.link_losses,
        'port failures': health.port_failures,
        'MCU resets': health.mcu_resets,
        'round-trip latency last (ms)': health.latency_last * ms,
        'round-trip latency median (ms)': health.latency_median * ms,
        'round-trip latency p99 (ms)': health.latency_p99 * ms,
        'round-trip latency max (ms)': health.latency_max * ms,
        'round-trip latency samples': health.latency_samples,
        'thermal load (fraction of budget)': health.thermal_load,
        'fault flags': health.fault_flags,
        'faults': ' '.join(fault_names(health.fault_flags)) or 'none',
        'watchdog trips': health.watchdog_trips,
        'heater commands received': health.commands,
        'heater command timeouts': health.command_timeouts,
        'heater command age (s)': health.command_age,
        'heating allowed': health.heating_allowed,
        'heater enabled': health.heater_enabled,
        'duty applied': health.duty_applied,
        'duty commanded': health.duty_commanded,
        'supply voltage (V)': health.supply_voltage,
        'position (rad)': health.position,
        'last error': health.last_error or 'none',
    }


# Several joints: simulator side
#
# A node serving N joints publishes three messages of N entries per tick. rclpy's conversion of
# a message with nested messages (ServoStateArray, PlantTruthArray) costs ~20-30 us an entry on
# this machine, more than stepping the plant (bench_simulator_node.py --breakdown), so those two
# are kept as their serialised (CDR) bytes, built once for a fixed list of joints (the names
# and the lengths never change, so neither does the layout), with each numeric field packed in
# place by one struct per message and published as bytes (rclpy's Publisher.publish takes
# serialised messages). The field offsets are found by serialising the message itself with
# each field changed (rmw's own layout, not a restatement of the CDR rules).

_PROBES = {1: (b'\x11', b'\x22'), 4: (b'\x11' * 4, b'\x22' * 4), 8: (b'\x11' * 8, b'\x22' * 8)}


class _PackedMessage:
    """A message of fixed layout as its serialised bytes, its numeric fields packed in place.

    ``fields``: [(obj, attribute, struct code)], ``obj`` the message or a message inside it;
    ``values`` holds the fields' present values in that order, `pack` returns the bytes.
    """

    def __init__(self, msg, fields):
        base = serialize_message(msg)
        order = '<' if base[1] & 1 else '>'    # the encapsulation: CDR_LE or CDR_BE
        offsets = []
        for obj, attribute, code in fields:
            size = struct.calcsize(code)
            old = getattr(obj, attribute)
            images = []
            for probe in _PROBES[size]:
                setattr(obj, attribute, struct.unpack(order + code, probe)[0])
                images.append(serialize_message(msg))
            setattr(obj, attribute, old)
            # Where the two images hold the two probes (rmw leaves padding bytes as they were
            # in memory: they may differ too).
            a, b = images
            found = [k for k, (x, y) in enumerate(zip(a, b)) if x != y
                     and a[k:k + size] == _PROBES[size][0] and b[k:k + size] == _PROBES[size][1]]
            if len(a) != len(base) or len(b) != len(base) or len(found) != 1:
                raise BowdenServoError(f'{type(msg).__name__}.{attribute}: no fixed place in '
                                       'the serialised message')
            offsets.append(found[0])
        # One struct per run of adjacent fields: the bytes between runs (string lengths,
        # sequence counts, padding) are the template's and stay as they are.
        self._runs = []
        for i in sorted(range(len(fields)), key=offsets.__getitem__):
            size = struct.calcsize(fields[i][2])
            if self._runs and self._runs[-1][1] == offsets[i]:
                run = self._runs[-1]
                run[1] += size
                run[2].append(i)
                run[3] += fields[i][2]
            else:
                self._runs.append([offsets[i], offsets[i] + size, [i], fields[i][2]])
        self._runs = [(struct.Struct(order + codes), start, indices)
                      for start, _, indices, codes in self._runs]
        self._buffer = bytearray(base)
        self.values = [getattr(obj, attribute) for obj, attribute, _ in fields]

    def pack(self):
        values, buffer = self.values, self._buffer
        for packer, start, indices in self._runs:
            packer.pack_into(buffer, start, *[values[i] for i in indices])
        return bytes(self._buffer)


def _stamped_fields(msg, codes):
    return [(msg.header.stamp, 'sec', 'i'), (msg.header.stamp, 'nanosec', 'I')] + [
        (msg, name, code) for name, code in codes]


class JointStatesOut:
    """One sensor_msgs/JointState for a fixed list of joints, refilled each tick.

    ``msg.position`` (rad) and ``msg.velocity`` (rad/s) are double arrays in ``names`` order;
    `fill` writes them (and the stamp) in place. `serialised` gives the same message as its
    bytes, packed in place: what goes out first each tick (publishing the message took 7 us
    for 12 joints, the bytes 2, packing them 2).
    """

    def __init__(self, names):
        self.msg = JointState()
        self.msg.name = list(names)
        self.msg.position = array('d', bytes(8 * len(names)))
        self.msg.velocity = array('d', bytes(8 * len(names)))
        self.msg.effort = array('d')
        n = len(names)
        self._packed = _PackedMessage(self.msg, _stamped_fields(self.msg, ()) + [
            (_Element(values, i), 'value', 'd') for values in (self.msg.position,
                                                               self.msg.velocity)
            for i in range(n)])
        self._count = n

    def serialised(self, stamp, positions, velocities):
        """The bytes of the message `fill` makes of the same values (``msg`` is left as it
        was)."""
        values, n = self._packed.values, self._count
        values[0:2] = stamp.sec, stamp.nanosec
        values[2:2 + n] = positions
        values[2 + n:2 + 2 * n] = velocities
        return self._packed.pack()

    def fill(self, stamp, positions, velocities):
        """Stamp (builtin_interfaces/Time) and every joint's position and velocity."""
        msg = self.msg
        msg.header.stamp = stamp
        msg.position[:] = array('d', positions)
        msg.velocity[:] = array('d', velocities)
        return msg


_SERVO_FIELDS = (('potentiometer_counts', 'I'), ('position', 'd'), ('duty_applied', 'd'),
                 ('duty_commanded', 'd'), ('supply_voltage', 'd'), ('fault_flags', 'I'),
                 ('command_latency', 'd'))
_TRUTH_FIELDS = (('wire_temperature', 'd'), ('tube_temperature', 'd'), ('wire_stress', 'd'),
                 ('martensite_fraction', 'd'), ('branch', 'b'), ('position', 'd'),
                 ('velocity', 'd'), ('heating_power', 'd'), ('wire_resistance', 'd'),
                 ('load_torque', 'd'))


class ServoStatesOut:
    """bowden_servo_msgs/ServoStateArray for a fixed list of joints, as serialised bytes."""

    def __init__(self, names, full_scales):
        """``full_scales``: each joint's potentiometer full scale (counts)."""
        msg = ServoStateArray()
        msg.servos = [ServoState(joint_name=name, potentiometer_full_scale=int(scale),
                                 heater_enabled=True, command_latency=math.nan)
                      for name, scale in zip(names, full_scales)]
        fields = _stamped_fields(msg, ())
        for entry in msg.servos:
            fields += _stamped_fields(entry, _SERVO_FIELDS)
        self._packed = _PackedMessage(msg, fields)
        self._width = 2 + len(_SERVO_FIELDS)

    def fill(self, index, stamp, counts, position, duty_applied, duty_commanded,
             supply_voltage, fault_flags, command_latency):
        """Entry ``index``: counts, angle (rad), duties in [0, 1], supply (V), the fault flags
        (ServoState.FAULT_*) and the latency (s, NaN for none) of the command in effect."""
        at = 2 + self._width * index
        self._packed.values[at:at + self._width] = (
            stamp.sec, stamp.nanosec, int(counts), float(position), float(duty_applied),
            float(duty_commanded), float(supply_voltage), int(fault_flags),
            float(command_latency))

    def publishable(self, stamp):
        """The serialised message with its own stamp ``stamp``, as filled this tick."""
        self._packed.values[0:2] = (stamp.sec, stamp.nanosec)
        return self._packed.pack()


class PlantTruthsOut:
    """bowden_servo_msgs/PlantTruthArray for a fixed list of joints, as serialised bytes."""

    def __init__(self, names):
        msg = PlantTruthArray()
        msg.joints = [PlantTruth(joint_name=name) for name in names]
        fields = _stamped_fields(msg, ())
        for entry in msg.joints:
            fields += _stamped_fields(entry, _TRUTH_FIELDS)
        self._packed = _PackedMessage(msg, fields)
        self._width = 2 + len(_TRUTH_FIELDS)

    def fill(self, index, stamp, wire_temperature, tube_temperature, wire_stress,
             martensite_fraction, branch, position, velocity, heating_power, wire_resistance,
             load_torque):
        """Entry ``index``, in PlantTruth's units (degC, Pa, rad, rad/s, W, ohm, N m); NaN
        tube temperature for a bare wire."""
        at = 2 + self._width * index
        self._packed.values[at:at + self._width] = (
            stamp.sec, stamp.nanosec, float(wire_temperature), float(tube_temperature),
            float(wire_stress), float(martensite_fraction), int(branch), float(position),
            float(velocity), float(heating_power), float(wire_resistance), float(load_torque))

    def publishable(self, stamp):
        """The serialised message with its own stamp ``stamp``, as filled this tick."""
        self._packed.values[0:2] = (stamp.sec, stamp.nanosec)
        return self._packed.pack()


def heater_duties_from_ros(msg, names):
    """The duties a HeaterCommandArray gives the joints ``names`` (a node's own).

    Returns ``(duties, refused)``: ``duties`` {joint: duty} for each of ``names`` the message
    names (entries for other joints are another node's and are ignored), ``refused`` a list
    of (joint, reason) whose entry applies 0 (heater off): a duty not finite or outside
    [0, 1], a joint named twice. A message whose stamps are not times, or whose arrays differ
    in length, is no command for any joint it names: all of ours in it are refused.
    """
    own = set(names)
    named = [n for n in msg.joint_names if n in own]
    if not named:
        return {}, []
    reason = None
    try:
        stamp_to_ns(msg.header.stamp, 'heater command')
        _check_source_stamp(msg.source_stamp)
    except CommandError as error:
        reason = str(error)
    if reason is None and len(msg.duty) != len(msg.joint_names):
        reason = (f'heater command has {len(msg.joint_names)} joint_names but '
                  f'{len(msg.duty)} duties')
    if reason is not None:
        return dict.fromkeys(named, 0.0), [(n, reason) for n in dict.fromkeys(named)]
    times = {}
    for name in named:
        times[name] = times.get(name, 0) + 1
    duties, refused = {}, []
    for name, duty in zip(msg.joint_names, msg.duty):
        if name not in own or name in duties:
            continue
        if times[name] > 1:
            duties[name] = 0.0
            refused.append((name, f'heater command names {name!r} {times[name]} times'))
        elif math.isfinite(duty) and 0.0 <= duty <= 1.0:
            duties[name] = float(duty)
        else:
            duties[name] = 0.0
            refused.append((name, f'heater command duty {duty} of {name!r} is not in [0, 1]'))
    return duties, refused


# Several joints: hardware interface
#
# One board's channels (core.link.hardware_link, `joints`): its ServoStateArray and
# joint_states per FEEDBACK frame, and the per-joint values of its diagnostics.

# LinkHealth values of one channel (channel 0's in a LinkHealth), left out of a board's status.
_CHANNEL_KEYS = ('thermal load (fraction of budget)', 'fault flags', 'faults',
                 'heater commands received', 'heater command timeouts',
                 'heater command age (s)', 'heater enabled', 'duty applied', 'duty commanded',
                 'position (rad)')


def joint_states_to_ros(names, stamp_ns, positions, velocities):
    """sensor_msgs/JointState of several joints: positions (rad), velocities (rad/s)."""
    msg = JointState()
    msg.header.stamp = time_from_ns(stamp_ns)
    msg.name = list(names)
    msg.position = [float(p) for p in positions]
    msg.velocity = [float(v) for v in velocities]
    return msg


def servo_samples_to_ros(names, stamp_ns, samples, command_latencies):
    """bowden_servo_msgs/ServoStateArray of one board: joint ``names[i]`` is ``samples[i]``
    (a `ServoSample`), with ``command_latencies[i]`` (s, NaN if unknown)."""
    msg = ServoStateArray()
    msg.header.stamp = time_from_ns(stamp_ns)
    msg.servos = [servo_sample_to_ros(name, stamp_ns, sample, latency)
                  for name, sample, latency in zip(names, samples, command_latencies)]
    return msg


def board_health_values(health):
    """A `LinkHealth` as the board's DiagnosticStatus values: the link, without the values
    of one channel (each joint's status has its own, `channel_health_values`)."""
    values = link_health_values(health)
    for key in _CHANNEL_KEYS:
        values.pop(key, None)
    return values


def channel_health_values(channel):
    """A `core.link.link_health.ChannelHealth` as DiagnosticStatus values, units in keys."""
    from bowden_servo_ros.core.link.link_health import fault_names
    return {
        'potentiometer counts': channel.pot_counts,
        'position (rad)': channel.position,
        'thermal load (fraction of budget)': channel.thermal_load,
        'fault flags': channel.fault_flags,
        'faults': ' '.join(fault_names(channel.fault_flags)) or 'none',
        'watchdog trips': channel.watchdog_trips,
        'heater commands received': channel.commands,
        'heater command timeouts': channel.command_timeouts,
        'heater command age (s)': channel.command_age,
        'heater enabled': channel.heater_enabled,
        'duty applied': channel.duty_applied,
        'duty commanded': channel.duty_commanded,
    }


def channel_config_values(channel):
    """A `core.link.hardware_link.ChannelConfig`'s calibration and limits as values."""
    return {
        'calibrated': channel.calibration.is_calibrated,
        'calibration zero (counts)': channel.calibration.zero_counts,
        'calibration gain (counts/rad)': channel.calibration.counts_per_radian,
        'calibration direction': channel.calibration.direction,
        'thermal limit (K above ambient)': channel.thermal_limit,
        'duty max': channel.duty_max,
        'heater command timeout (s)': channel.command_timeout,
        'position limits (rad)': f'{channel.position_min:g} .. {channel.position_max:g}',
    }


# Several joints: controller side
#
# A controller serving N joints reads joint_command and joint_states (JointState, any subset of
# its joints per message), servo/state (ServoStateArray) and joint_trajectory, and publishes a
# HeaterCommandArray and a ControllerStateArray per joint_states message. The ControllerState
# entries are nested messages (rclpy converts those at ~20-30 us an entry), so the array is kept
# as its serialised bytes per set of joints answered, as the simulator's arrays are.


# joint_states taken raw: rclpy's conversion of a JointState of 12 joints cost 17 us here (a
# Python object for every name and value), ahead of the step that answers it.
_Stamp = collections.namedtuple('_Stamp', 'sec nanosec')
_Header = collections.namedtuple('_Header', 'stamp frame_id')
JointStateView = collections.namedtuple('JointStateView', 'header name position velocity effort')
JointStateView.__doc__ = """A sensor_msgs/JointState's fields read from its bytes (`JointStatesIn`):
``header.stamp.sec`` / ``.nanosec``, ``header.frame_id``, and ``name``, ``position``,
``velocity``, ``effort`` as tuples; what `stamp_to_ns` and `joint_positions_from_ros` read."""


class JointStatesIn:
    """sensor_msgs/JointState from its serialised (CDR) bytes, as a `JointStateView`.

    A publisher sends the same names message after message: the bytes of the last name
    sequence are kept, and a message that repeats them takes the decoded names again.
    CDR: each primitive aligned to its size, counted from the end of the 4-byte encapsulation
    header, whose second byte says the byte order.
    """

    def __init__(self):
        self._block = None   # the name sequence's bytes, count included, last decoded
        self._names = ()

    def parse(self, data, topic='joint_states'):
        """The message of ``data``; CommandError naming ``topic`` if the bytes are not a
        JointState. The stamp is not checked here (`stamp_to_ns`)."""
        if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise CommandError(topic, f'is not CDR (encapsulation {bytes(data[:4])!r})')
        order = '<' if data[1] else '>'
        head, count, _ = _CDR_STRUCTS[order]
        try:
            sec, nanosec, n = head.unpack_from(data, 4)       # stamp, frame_id's length
            end = 16 + n
            if n < 1 or end > len(data):
                raise struct.error('frame_id')
            frame_id = bytes(data[16:end - 1]).decode('utf-8', 'replace')
            start = at = end + (-(end - 4) % 4)
            block = self._block
            if block is not None and data[start:start + len(block)] == block:
                names, at = self._names, start + len(block)
            else:
                (k,) = count.unpack_from(data, at)
                at += 4
                names = []
                for _ in range(k):
                    at += -(at - 4) % 4
                    (n,) = count.unpack_from(data, at)
                    end = at + 4 + n
                    if n < 1 or end > len(data):
                        raise struct.error('name')
                    names.append(bytes(data[at + 4:end - 1]).decode('utf-8', 'replace'))
                    at = end
                names = tuple(names)
                self._block, self._names = bytes(data[start:at]), names
            arrays = []
            for _ in range(3):                                # position, velocity, effort
                at += -(at - 4) % 4
                (k,) = count.unpack_from(data, at)
                at += 4
                if k:
                    at += -(at - 4) % 8
                    if at + 8 * k > len(data):
                        raise struct.error('values')
                    arrays.append(struct.unpack_from(f'{order}{k}d', data, at))
                    at += 8 * k
                else:
                    arrays.append(())
        except struct.error:
            raise CommandError(topic, f'is not a JointState ({len(data)} bytes)') from None
        return JointStateView(_Header(_Stamp(sec, nanosec), frame_id), names, *arrays)


def joint_positions_from_ros(msg, names, topic='joint_command'):
    """The positions (rad) a JointState gives the joints ``names`` (a node's own).

    Returns ``(positions, refused)``: ``positions`` {joint: rad} for each of ``names`` the
    message names soundly (entries of other joints are ignored), ``refused`` [(joint, reason)]
    for the others it names: named twice, or a position not finite. A message whose arrays do
    not match ``name`` in length (position; velocity and effort: equal or empty) is malformed:
    every joint of ours it names is refused.
    """
    own = set(names)
    named = [n for n in msg.name if n in own]
    if not named:
        return {}, []
    count = len(msg.name)
    reason = None
    if len(msg.position) != count:
        reason = f'{topic} has {count} names but {len(msg.position)} positions'
    else:
        for field in ('velocity', 'effort'):
            n = len(getattr(msg, field))
            if n not in (0, count):
                reason = f'{topic} has {count} names but {n} {field} values'
    if reason is not None:
        return {}, [(n, reason) for n in dict.fromkeys(named)]
    positions, refused, twice = {}, [], set()
    for name, position in zip(msg.name, msg.position):
        if name not in own or name in twice:
            continue
        if name in positions:
            del positions[name]
            twice.add(name)
            refused.append((name, f'{topic} names {name!r} more than once: which is meant?'))
        elif math.isfinite(position):
            positions[name] = float(position)
        else:
            positions[name] = None
    for name in [n for n, p in positions.items() if p is None]:
        del positions[name]
        refused.append((name, f'{topic} position of {name!r} is not finite'))
    return positions, refused


def heater_commands_to_ros(names, stamp_ns, duties, source_stamp_ns=0):
    """bowden_servo_msgs/HeaterCommandArray: ``duties[i]`` (in [0, 1]) for joint ``names[i]``."""
    msg = HeaterCommandArray()
    msg.header.stamp = time_from_ns(stamp_ns)
    msg.joint_names = list(names)
    msg.duty = array('d', duties)
    msg.source_stamp = time_from_ns(source_stamp_ns)
    return msg


class _Element:
    """Element ``index`` of a message's numeric array field, as an attribute ``value`` (so that
    `_PackedMessage` finds its place like a field's)."""

    def __init__(self, sequence, index):
        self._sequence = sequence
        self._index = index

    @property
    def value(self):
        return self._sequence[self._index]

    @value.setter
    def value(self, value):
        self._sequence[self._index] = value


class HeaterCommandsOut:
    """`heater_commands_to_ros`'s message for a fixed list of joints, as serialised bytes.

    The heater command is what the loop waits on after the laws ran: packed in place it is out
    in a few us, where building the message for rclpy took 15 (12 joints).
    """

    def __init__(self, names):
        msg = HeaterCommandArray()
        msg.joint_names = list(names)
        msg.duty = array('d', bytes(8 * len(names)))
        fields = [(msg.header.stamp, 'sec', 'i'), (msg.header.stamp, 'nanosec', 'I')]
        fields += [(_Element(msg.duty, i), 'value', 'd') for i in range(len(names))]
        fields += [(msg.source_stamp, 'sec', 'i'), (msg.source_stamp, 'nanosec', 'I')]
        self._packed = _PackedMessage(msg, fields)
        self._count = len(names)

    def serialised(self, stamp_ns, duties, source_stamp_ns=0):
        """The message stamped ``stamp_ns``: ``duties[i]`` (in [0, 1]) for joint ``names[i]``,
        answering the measurement of ``source_stamp_ns`` (0: none); int ns, negative as 0."""
        values, n = self._packed.values, self._count
        values[0:2] = divmod(max(0, int(stamp_ns)), 1_000_000_000)
        values[2:2 + n] = [float(d) for d in duties]
        values[2 + n:4 + n] = divmod(max(0, int(source_stamp_ns)), 1_000_000_000)
        return self._packed.pack()


_CONTROLLER_FIELDS = (('mode', 'B'), ('reference', 'd'), ('position', 'd'), ('error', 'd'),
                      ('error_rate', 'd'), ('error_acceleration', 'd'),
                      ('sliding_variable', 'd'), ('duty', 'd'))


class ControllerStatesOut:
    """bowden_servo_msgs/ControllerStateArray of a fixed list of joints, as serialised bytes.

    ``algorithms[i]``: joint ``names[i]``'s law ('smc', 'pid'). `fill` each entry, then
    `publishable` (each entry is stamped with the array's stamp).
    """

    def __init__(self, names, algorithms):
        msg = ControllerStateArray()
        msg.joints = [ControllerState(joint_name=name, algorithm=algorithm)
                      for name, algorithm in zip(names, algorithms)]
        msg.reference_velocity = array('d', bytes(8 * len(names)))
        fields = _stamped_fields(msg, ())
        for entry in msg.joints:
            fields += _stamped_fields(entry, _CONTROLLER_FIELDS)
        fields += [(_Element(msg.reference_velocity, i), 'value', 'd')
                   for i in range(len(names))]
        self._packed = _PackedMessage(msg, fields)
        self._width = 2 + len(_CONTROLLER_FIELDS)
        self._velocity_at = 2 + self._width * len(names)
        # bool has no two probes of one byte: its place is where False and True differ.
        self._saturated = []
        for entry in msg.joints:
            at = None
            for _ in range(3):   # padding bytes may differ too, by chance even as 1 and 0
                entry.saturated = True
                on = serialize_message(msg)
                entry.saturated = False
                off = serialize_message(msg)
                found = {k for k, (x, y) in enumerate(zip(on, off)) if x == 1 and y == 0}
                at = found if at is None else at & found
            at = sorted(at)
            if len(at) != 1:
                raise BowdenServoError('ControllerState.saturated: no fixed place in the '
                                       'serialised message')
            self._saturated.append(at[0])
        self._flags = [False] * len(names)

    def fill(self, index, stamp, mode, reference, position, error, error_rate,
             error_acceleration, sliding_variable, duty, saturated, reference_velocity):
        """Entry ``index`` in ControllerState's units (rad, rad/s, rad/s^2; duty in [0, 1])
        and its reference velocity (rad/s)."""
        at = 2 + self._width * index
        self._packed.values[at:at + self._width] = (
            stamp.sec, stamp.nanosec, int(mode), float(reference), float(position),
            float(error), float(error_rate), float(error_acceleration),
            float(sliding_variable), float(duty))
        self._packed.values[self._velocity_at + index] = float(reference_velocity)
        self._flags[index] = bool(saturated)

    def publishable(self, stamp):
        """The serialised message with its own stamp ``stamp``, as filled."""
        self._packed.values[0:2] = (stamp.sec, stamp.nanosec)
        buffer = self._packed._buffer
        for at, flag in zip(self._saturated, self._flags):
            buffer[at] = flag
        return self._packed.pack()


def servo_states_supply_from_cdr(data):
    """[(joint_name, supply_voltage V, command_latency s)] of a serialised ServoStateArray.

    The controller needs only these two fields of each entry; rclpy's conversion of the array
    builds every field of every nested entry (~25 us an entry). Raises BagError (a
    BowdenServoError) for bytes that are not such a message.
    """
    from bowden_servo_ros.core.bags.cdr import CdrReader
    r = CdrReader(data)
    r.header()
    out = []
    for _ in range(r.uint32()):
        r.header()
        name = r.string()
        r.uint32(), r.uint32()                          # potentiometer counts, full scale
        r.float64(), r.float64(), r.float64()           # position, duty applied, commanded
        supply = r.float64()
        r.offset += 1                                   # heater_enabled (bool)
        r.uint32()                                      # fault_flags
        out.append((name, supply, r.float64()))
    return out


def trajectory_from_ros(msg):
    """trajectory_msgs/JointTrajectory -> (joint names, [TrajectoryPoint], start ns or None).

    The header stamp is the start; a zero stamp means now (None). Raises CommandError naming
    joint_trajectory for a stamp or a time_from_start that is not a time.
    """
    from bowden_servo_ros.core.control.trajectory import TrajectoryPoint
    start_ns = stamp_to_ns(msg.header.stamp, 'joint_trajectory')
    points = []
    for i, p in enumerate(msg.points):
        t = p.time_from_start
        if t.sec < 0 or not 0 <= t.nanosec < 1_000_000_000:
            raise CommandError('joint_trajectory', f'point {i}: time_from_start {t.sec} s '
                               f'{t.nanosec} ns is not a duration')
        points.append(TrajectoryPoint(t.sec + 1e-9 * t.nanosec, tuple(p.positions),
                                      tuple(p.velocities), tuple(p.accelerations)))
    return list(msg.joint_names), points, (start_ns or None)


# The estimator: servo/state in, servo/estimate out, as serialised bytes
#
# At 200 Hz rclpy's conversions cost more than the filter: taking a ServoState as a message
# builds every field's Python object (~0.1 ms), and so does building a ServoEstimate to publish.
# The estimator takes servo/state raw and reads the five fields it uses; it publishes the
# estimate as the bytes of a ServoEstimate template for its joint, packed in place.


_CDR_STRUCTS = {order: (struct.Struct(order + 'iII'), struct.Struct(order + 'I'),
                        struct.Struct(order + 'dddd')) for order in '<>'}


def servo_state_fields_from_cdr(data, topic='servo/state'):
    """The estimator's fields of a serialised bowden_servo_msgs/ServoState:
    ``(stamp ns, joint_name, position rad, duty_applied, supply_voltage V)``.

    CommandError naming ``topic`` if the bytes are not a ServoState or the stamp not a time
    (as `stamp_to_ns`). CDR: each primitive aligned to its size, counted from the end of the
    4-byte encapsulation header, whose second byte says the byte order.
    """
    if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
        raise CommandError(topic, f'is not CDR (encapsulation {bytes(data[:4])!r})')
    head, count, doubles = _CDR_STRUCTS['<' if data[1] else '>']
    try:
        sec, nanosec, n = head.unpack_from(data, 4)       # stamp, frame_id's length
        at = 16 + n
        at += -(at - 4) % 4
        (n,) = count.unpack_from(data, at)                # joint_name's length (with its NUL)
        end = at + 4 + n
        if n < 1 or end > len(data):
            raise struct.error('joint_name')
        joint_name = bytes(data[at + 4:end - 1]).decode('utf-8', 'replace')
        at = end + (-(end - 4) % 4) + 8                   # past potentiometer_counts, full scale
        at += -(at - 4) % 8
        position, duty_applied, _, supply_voltage = doubles.unpack_from(data, at)
    except struct.error:
        raise CommandError(topic, f'is not a ServoState ({len(data)} bytes)') from None
    if sec < 0:
        raise CommandError(topic, f'header.stamp.sec {sec} is negative')
    if not nanosec < 1_000_000_000:
        raise CommandError(topic, f'header.stamp.nanosec {nanosec} is not below 1e9')
    return sec * 1_000_000_000 + nanosec, joint_name, position, duty_applied, supply_voltage


_ESTIMATE_FIELDS = (('wire_temperature', 'd'), ('wire_temperature_variance', 'd'),
                    ('tube_temperature', 'd'), ('tube_temperature_variance', 'd'),
                    ('martensite_fraction', 'd'), ('martensite_fraction_variance', 'd'),
                    ('branch', 'b'), ('branch_slope', 'd'), ('heating_power', 'd'))


class ServoEstimateOut:
    """bowden_servo_msgs/ServoEstimate of one joint as serialised bytes (the fields of
    `servo_estimate_to_ros`).

    The layout is `_PackedMessage`'s (found by probing rmw's own serialisation), turned into one
    struct for the whole message, the bytes between the fields' three runs (the encapsulation,
    the strings, the padding) as constants: one pack call per estimate (a third of the time of
    packing the runs into a template and copying it).
    """

    def __init__(self, joint_name):
        msg = ServoEstimate(joint_name=joint_name)
        packed = _PackedMessage(msg, _stamped_fields(msg, _ESTIMATE_FIELDS))
        runs = [(start, packer) for packer, start, indices in packed._runs]
        if [i for _, _, indices in packed._runs for i in indices] != list(range(11)) \
                or len(runs) != 3:
            raise BowdenServoError('ServoEstimate: the fields are not in three runs in their '
                                   'order in the serialised message')
        template = bytes(packed._buffer)
        layout, self._constants, at = runs[0][1].format[0], [], 0
        for start, packer in runs:
            layout += f'{start - at}s' + packer.format[1:]
            self._constants.append(template[at:start])
            at = start + packer.size
        layout += f'{len(template) - at}s'
        self._constants.append(template[at:])
        self._struct = struct.Struct(layout)

    def serialised(self, stamp_ns, estimate):
        """The message of `core.model.estimator.Estimate` ``estimate``, stamped ``stamp_ns``
        (int ns, >= 0: the sample it estimates)."""
        e = estimate
        c0, c1, c2, c3 = self._constants
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        return self._struct.pack(
            c0, sec, nanosec, c1, e.temperature, e.temperature_variance, e.tube_temperature,
            e.tube_temperature_variance, e.martensite_fraction, e.martensite_fraction_variance,
            e.branch, c2, e.branch_slope, e.heating_power, c3)
