"""The `hardware_interface` node: the real servo on its serial link, as a managed node.

Lifecycle: configure opens ``port`` and shakes hands (a missing port, a silent MCU or another
protocol version fail it, and the log says which); activate clears the MCU's faults and
enables the heater, and is refused while the calibration is missing; deactivate, cleanup,
shutdown, an error and SIGINT/SIGTERM send duty 0 and disable the heater before anything else.

While configured the serial reader thread of `core.link.hardware_link.HardwareLink` publishes
``servo/state`` for every FEEDBACK frame (and once with FAULT_LINK_LOST when feedback stops)
and, once calibrated, ``joint_states``; while active ``servo/heater_command`` reaches the
heater, and a command older than ``timeouts.heater_command`` turns it off. ``/diagnostics``
carries the link's health, the thermal budget, the calibration and the faults. The link
reconnects by itself; the rules are in core/link/hardware_link.py, with the calibration procedure
(`Calibration`).

With ``joints: [a, b, ...]`` the node serves one microcontroller's heater channels, joint i
on channel i (the MCU must count at least that many; configure fails otherwise): one
``joint_states`` with its joints, ``servo/state`` as a ServoStateArray, ``servo/heater_command``
as a HeaterCommandArray of which it takes its own joints' entries (a robot of 12 joints has
two boards, two nodes), and on ``/diagnostics`` one status for the link and one per joint.
The per-channel parameters (`PER_JOINT`) may be set per joint (``<joint>.<parameter>``). A
channel whose potentiometer reads open or shorted is cut by the MCU and flagged in its
ServoState; its joint leaves joint_states (its angle is meaningless) while the other joints go
on. A lost link turns every channel off.

The safety parameters (`SAFETY_PARAMETERS`, and their per-joint copies) are bounded by the
firmware's compiled ceilings and read-only while the node is active. No request ends the
node: a lifecycle transition that is not possible from the current state is refused
(ChangeState answers success false) and logged, where rclpy would let its RCLError escape the
spin.
"""

from dataclasses import dataclass
import functools
import math
import traceback

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import HeaterCommand, HeaterCommandArray, ServoState, \
    ServoStateArray

from bowden_servo_ros.core.errors import BowdenServoError, ParameterError
from bowden_servo_ros.core.link.calibration import Calibration
from bowden_servo_ros.core.link.hardware_link import (
    ChannelConfig, HardwareLink, HardwareLinkConfig, HOST_TIMEOUT_CEILING, MAX_CHANNELS,
    THERMAL_LIMIT_CEILING, WATCHDOG_CEILING)
from bowden_servo_ros.core.link.link_health import assess, assess_channel, fault_names
from bowden_servo_ros.core.model.plant import PotentiometerParameters
from bowden_servo_ros.core.link.protocol import (
    ADC_FULL_SCALE, BAUD_RATE, FaultFlags, FEEDBACK_RATE_MAX_HZ, FEEDBACK_RATE_MIN_HZ,
    POT_RAIL_MARGIN)
from bowden_servo_ros.ros import conversions
from bowden_servo_ros.ros.joints import build_joint, joint_list, joints_spec, per_joint_specs
from bowden_servo_ros.ros.node_main import run_node
from bowden_servo_ros.ros.endpoints import JOINT_STATES_QOS, publisher, subscription
from bowden_servo_ros.ros.parameters import parameter_overrides, grouped, joint_name_spec, \
    ParameterSpec, ParameterTable
from bowden_servo_ros.ros.spinning import spin_ticked

# The shipped calibration is the emulator's potentiometer; a real servo must be calibrated.
EMULATOR_CALIBRATION = Calibration.from_potentiometer(PotentiometerParameters())
LINK = HardwareLinkConfig()
PORT_EXAMPLE = '/dev/serial/by-id/usb-Arduino__www.arduino.cc__0043_SERIAL-if00'
POSITION_GUARD_RAD = 1.2     # rad, the widest angle guard (about 69 deg)

SPECS = [
    joint_name_spec(),
    joints_spec(f'heater channel of the MCU (joint i on channel i, at most {MAX_CHANNELS})'),
    ParameterSpec('autostart', False, 'Configure and activate at start, as the launch files '
                  'do; false: wait for lifecycle transitions', read_only=True),
    ParameterSpec('port', PORT_EXAMPLE, 'Serial port of the servo MCU; a /dev/serial/by-id '
                  'path names the board and survives replugging', read_only=True),
    ParameterSpec('baud', BAUD_RATE, f'Serial baud rate, 8N1 (the firmware runs {BAUD_RATE})',
                  'bit/s', 1200, 2000000, read_only=True),
    ParameterSpec('feedback_rate', LINK.feedback_rate, 'FEEDBACK rate asked of the MCU, a '
                  'whole number; joint_states and servo/state follow it', 'Hz',
                  float(FEEDBACK_RATE_MIN_HZ), float(FEEDBACK_RATE_MAX_HZ),
                  read_only=True),
    ParameterSpec('velocity_filter', LINK.velocity_filter, 'Time constant of the low-pass on '
                  'the differentiated angle (joint_states velocity); 0 = raw', 's', 0.0, 1.0),
    ParameterSpec('diagnostics_period', 1.0, 'Period of /diagnostics', 's', 0.1, 60.0,
                  read_only=True),
    ParameterSpec('timeouts.handshake', LINK.handshake_timeout, 'HELLO retries before '
                  'configure fails, or before a reconnect reopens the port', 's', 0.1, 30.0,
                  read_only=True),
    ParameterSpec('timeouts.feedback', LINK.feedback_timeout, 'Gap in fresh feedback that '
                  'counts as a lost link: heater off, new handshake; read-only while active',
                  's', 0.01, HOST_TIMEOUT_CEILING),
    ParameterSpec('timeouts.feedback_age', LINK.feedback_age, 'Age by the MCU clock beyond '
                  'which a FEEDBACK sample is stale: dropped, counted, never published; at '
                  'least two feedback periods, at most timeouts.feedback; read-only while '
                  'active', 's', 0.01, HOST_TIMEOUT_CEILING),
    ParameterSpec('timeouts.heater_command', LINK.command_timeout, 'Age of the last heater '
                  'command after which the duty is 0 (host side); read-only while active', 's',
                  0.001, HOST_TIMEOUT_CEILING),
    ParameterSpec('reconnect.backoff_min', LINK.backoff_min, 'First wait before reopening a '
                  'failed port', 's', 0.01, 10.0, read_only=True),
    ParameterSpec('reconnect.backoff_max', LINK.backoff_max, 'Longest wait between attempts '
                  '(the wait doubles)', 's', 0.01, 60.0, read_only=True),
    ParameterSpec('mcu.watchdog_timeout', LINK.watchdog_timeout, 'MCU watchdog: longest gap '
                  'between SET_DUTY frames before the MCU cuts the heater (firmware ceiling '
                  f'{WATCHDOG_CEILING:g} s); read-only while active', 's', 0.01,
                  WATCHDOG_CEILING),
    ParameterSpec('mcu.duty_max', LINK.duty_max, 'Largest duty the MCU applies (it lowers it '
                  'further above 13 V); read-only while active', '1', 0.0, 1.0),
    ParameterSpec('mcu.thermal_limit', LINK.thermal_limit, 'MCU thermal budget: the wire\'s '
                  'rise above ambient, as the MCU models it on two nodes (wire and tube), at '
                  'which it cuts the heater (firmware/PROTOCOL.md, "Thermal budget"); the '
                  f'firmware ceiling {THERMAL_LIMIT_CEILING:g} K can only be made stricter; '
                  'read-only while active', 'K', 1.0, THERMAL_LIMIT_CEILING),
    # An open or shorted wiper reads its rail; a threshold at the rail (0, 4095) never trips.
    ParameterSpec('mcu.pot_open_below', LINK.pot_open_below, 'Potentiometer reading below '
                  'which the MCU latches POT_OPEN', 'counts', POT_RAIL_MARGIN,
                  ADC_FULL_SCALE // 2),
    ParameterSpec('mcu.pot_shorted_above', LINK.pot_shorted_above, 'Potentiometer reading '
                  'above which the MCU latches POT_SHORTED', 'counts', ADC_FULL_SCALE // 2 + 1,
                  ADC_FULL_SCALE - POT_RAIL_MARGIN),
    # Within POSITION_GUARD_RAD of mid-stroke: past it the rocker is beyond any stop of a
    # +-45 deg servo [paper], and a guard set there would never hold the heater off.
    ParameterSpec('limits.position_min', LINK.position_min, 'Lowest plausible joint angle; '
                  'below it diagnostics warn (check the calibration)', 'rad',
                  -POSITION_GUARD_RAD, POSITION_GUARD_RAD),
    ParameterSpec('limits.position_max', LINK.position_max, 'Joint angle above which the '
                  'heater is held off (heating raises the angle)', 'rad',
                  -POSITION_GUARD_RAD, POSITION_GUARD_RAD),
    ParameterSpec('calibration.zero_counts', EMULATOR_CALIBRATION.zero_counts,
                  'Potentiometer reading at joint angle 0 (mid-stroke)', 'counts', 0.0,
                  float(ADC_FULL_SCALE)),
    ParameterSpec('calibration.counts_per_radian', EMULATOR_CALIBRATION.counts_per_radian,
                  'Potentiometer counts per rad; 0 = not calibrated: the node will not '
                  'activate', 'counts/rad', 0.0, 1e5),
    ParameterSpec('calibration.direction', EMULATOR_CALIBRATION.direction, '+1 if the counts '
                  'rise with the angle, -1 if they fall', choices=(1, -1)),
]

# Bounded by the firmware's ceilings, and read-only while active (a change needs deactivate).
SAFETY_PARAMETERS = ('timeouts.heater_command', 'timeouts.feedback', 'timeouts.feedback_age',
                     'mcu.watchdog_timeout', 'mcu.duty_max', 'mcu.thermal_limit')
# The parameters of one heater channel: <joint>.<name> sets one joint's own.
PER_JOINT = frozenset((
    'timeouts.heater_command', 'velocity_filter', 'mcu.watchdog_timeout', 'mcu.duty_max',
    'mcu.thermal_limit', 'mcu.pot_open_below', 'mcu.pot_shorted_above', 'limits.position_min',
    'limits.position_max', 'calibration.zero_counts', 'calibration.counts_per_radian',
    'calibration.direction'))
# Core fields that the parameter table cannot match to a parameter by name.
FIELD_NAMES = {'command_timeout': 'timeouts.heater_command',
               'feedback_timeout': 'timeouts.feedback', 'feedback_age': 'timeouts.feedback_age',
               'handshake_timeout': 'timeouts.handshake'}
# A channel reading these has no angle to publish: its joint leaves joint_states.
POT_FAULTS = int(FaultFlags.POT_OPEN | FaultFlags.POT_SHORTED)


def node_specs(overrides):
    """SPECS with the per-joint overrides of ``joints`` given in ``overrides`` (files, -p)."""
    joints = joint_list(overrides.get('joints'), SPECS)
    return list(SPECS) + per_joint_specs(SPECS, joints, overrides, PER_JOINT)


def _shared_name(name, joints):
    """The shared parameter a name stands for: itself, or the one a joint's override sets."""
    joint, _, rest = name.partition('.')
    return rest if joint in joints and rest else name


def _channel_config(values):
    """One joint's `ChannelConfig` from its values (`joint_values`); a refusal names the
    parameter, so that `build_joint` can name the joint's own."""
    try:
        return ChannelConfig(
            joint=values['joint_name'], command_timeout=values['timeouts.heater_command'],
            velocity_filter=values['velocity_filter'],
            calibration=Calibration(**grouped(values, 'calibration')),
            **grouped(values, 'mcu'), **grouped(values, 'limits'))
    except ParameterError as error:
        raise ParameterError(FIELD_NAMES.get(error.name, error.name), error.value,
                             error.reason) from None


def _said(callback):
    """A transition callback whose unexpected error is logged before rclpy takes it.

    rclpy turns an exception in a transition callback into ERROR without a word (the node goes
    to errorprocessing, then on_error turns the heater off); this says what it was.
    """
    @functools.wraps(callback)
    def wrapper(self, state):
        try:
            return callback(self, state)
        except Exception as error:
            self.get_logger().error(f'{callback.__name__} failed: {error!r}\n'
                                    + traceback.format_exc())
            raise
    return wrapper


@dataclass(frozen=True)
class HardwareInterfaceConfig:
    """The node's parameters, validated."""

    joint_name: str
    joints: tuple             # joint names, channel order; () = the single joint joint_name
    diagnostics_period: float
    link: HardwareLinkConfig

    @classmethod
    def from_values(cls, values):
        if not values['joint_name']:
            raise ParameterError('joint_name', values['joint_name'], 'must not be empty')
        joints = joint_list(values.get('joints'), SPECS)
        if len(joints) > MAX_CHANNELS:
            raise ParameterError('joints', list(joints), f'one MCU drives at most '
                                 f'{MAX_CHANNELS} channels: run a node per board')
        channels = tuple(build_joint(_channel_config, values, joint, PER_JOINT, SPECS)
                         for joint in joints)
        timeouts, reconnect = grouped(values, 'timeouts'), grouped(values, 'reconnect')
        link = HardwareLinkConfig(
            port=values['port'], baud=values['baud'], feedback_rate=values['feedback_rate'],
            velocity_filter=values['velocity_filter'],
            handshake_timeout=timeouts['handshake'], feedback_timeout=timeouts['feedback'],
            feedback_age=timeouts['feedback_age'], command_timeout=timeouts['heater_command'],
            backoff_min=reconnect['backoff_min'], backoff_max=reconnect['backoff_max'],
            calibration=Calibration(**grouped(values, 'calibration')),
            joints=channels, **grouped(values, 'mcu'), **grouped(values, 'limits'))
        return cls(values['joint_name'], joints, values['diagnostics_period'], link)

    @property
    def names(self):
        """The joint of each channel, channel order."""
        return self.joints or (self.joint_name,)


class HardwareInterfaceNode(LifecycleNode):
    """The servo's serial link on the topics of the simulator, managed."""

    def __init__(self):
        super().__init__('hardware_interface')
        self.hardware = None
        self.lifecycle_state = 'unconfigured'
        self.transitions_refused = 0
        self._guard_change_state()
        self.parameters = ParameterTable(self, node_specs(parameter_overrides(self)),
                                         self._build_config, self._apply_config,
                                         names=FIELD_NAMES)
        cfg = self.parameters.config
        self.joint_names = cfg.names
        self.several = bool(cfg.joints)
        self._index = {name: i for i, name in enumerate(self.joint_names)}
        self.joint_pub = self.state_pub = None
        self.diagnostics_pub = publisher(self, DiagnosticArray, '/diagnostics', 10)
        # Created here, not in on_configure, so that spin_ticked can wait on it; commands
        # reach the heater only while active (HardwareLink.enable).
        if self.several:
            self.heater_sub = subscription(self, HeaterCommandArray, 'servo/heater_command',
                                           self._on_heater_commands, 10)
        else:
            self.heater_sub = subscription(self, HeaterCommand, 'servo/heater_command',
                                           self._on_heater_command, 10)
        count = len(self.joint_names)
        self.commands_refused = [0] * count
        self.command_latency = [math.nan] * count  # s, of each joint's latest heater command
        if self.several:
            self.get_logger().info(f'hardware interface for joints {", ".join(cfg.joints)} '
                                   f'(channels 0-{count - 1}) on {cfg.link.port}: configure '
                                   'to connect')
        else:
            self.get_logger().info(f'hardware interface for joint {cfg.joint_name!r} on '
                                   f'{cfg.link.port}: configure to connect')

    def _guard_change_state(self):
        """Refuse an impossible transition (wrong state, unknown id) instead of dying of it."""
        service = self._service_change_state
        handle = service.callback

        def guarded(request, response):
            try:
                return handle(request, response)
            except _rclpy.RCLError as error:
                self.transitions_refused += 1
                what = request.transition.label or f'id {request.transition.id}'
                self.get_logger().error(
                    f'lifecycle transition {what} refused in state {self.lifecycle_state}: '
                    f'{str(error).splitlines()[0]}')
                response.success = False
                return response

        service.callback = guarded

    def _build_config(self, values):
        parameters = getattr(self, 'parameters', None)
        joints = joint_list(values.get('joints'), SPECS)
        if parameters is not None and self.lifecycle_state == 'active':
            for name, value in values.items():
                if (_shared_name(name, joints) in SAFETY_PARAMETERS
                        and value != parameters.values[name]):
                    raise ParameterError(name, value, 'read-only while active: '
                                         'deactivate first (a safety limit)')
        cfg = HardwareInterfaceConfig.from_values(values)
        hardware = getattr(self, 'hardware', None)
        if hardware is not None and hardware.heating_allowed:
            for new, old in zip(cfg.link.channels, hardware.config.channels):
                if new.calibration != old.calibration:
                    name = f'{new.joint}.calibration' if new.joint else 'calibration'
                    raise ParameterError(name, new.calibration,
                                         'cannot change while active: deactivate first')
        return cfg

    def _apply_config(self, cfg):
        if self.hardware is not None:
            self.hardware.set_config(cfg.link)

    # ---- lifecycle

    def autostart(self):
        """Configure, then activate; a failure is logged and leaves the node where it stopped."""
        self.trigger_configure()
        if self.lifecycle_state == 'inactive':
            self.trigger_activate()

    @_said
    def on_configure(self, state):
        """Open the port and shake hands: SUCCESS -> inactive, FAILURE -> unconfigured."""
        cfg = self.parameters.config
        self.joint_pub = publisher(self, JointState, 'joint_states', JOINT_STATES_QOS)
        self.state_pub = publisher(self, ServoStateArray if self.several else ServoState,
                                   'servo/state', 10)
        self.hardware = HardwareLink(
            cfg.link, self._publish_samples if self.several else self._publish_sample,
            self._on_link_event)
        try:
            hello = self.hardware.open()
        except BowdenServoError as error:
            self.get_logger().error(f'configure failed: {error}')
            self._release(None)   # nothing was opened
            return TransitionCallbackReturn.FAILURE
        missing = [c.joint or cfg.joint_name for c in cfg.link.channels
                   if not c.calibration.is_calibrated]
        calibration = ('calibrated' if not missing else
                       f'NOT calibrated ({", ".join(missing)}): activate is refused')
        board = (f', {hello.channels} heater channel(s), joints on 0-{len(cfg.joints) - 1}'
                 if self.several else '')
        self.get_logger().info(f'connected to {hello.firmware} on {cfg.link.port} (reset cause '
                               f'{hello.reset_cause_flags.name}{board}); {calibration}')
        self.lifecycle_state = 'inactive'
        return TransitionCallbackReturn.SUCCESS

    @_said
    def on_activate(self, state):
        """Enable the heater: SUCCESS -> active, FAILURE (uncalibrated, faults) -> inactive."""
        try:
            self.hardware.enable()
        except BowdenServoError as error:
            faults = fault_names(self.hardware.health().fault_flags)
            self.get_logger().error(f'activate refused: {error}'
                                    + (f' (MCU faults: {", ".join(faults)})' if faults else ''))
            return TransitionCallbackReturn.FAILURE
        if self.several:
            # A potentiometer fault outlives the enable's clear; the others heal by themselves.
            cut = [f'{c.joint} ({", ".join(fault_names(c.fault_flags & POT_FAULTS))})'
                   for c in self.hardware.health().channels if c.fault_flags & POT_FAULTS]
            if cut:
                self.get_logger().warning('active, but these channels stay cut until their '
                                          'potentiometer reads again and the node is '
                                          'activated again: ' + '; '.join(cut))
        self.get_logger().info('active: heater enabled, waiting for fresh feedback')
        self.lifecycle_state = 'active'
        return TransitionCallbackReturn.SUCCESS

    @_said
    def on_deactivate(self, state):
        """Heater off, then SUCCESS -> inactive."""
        self._heater_off('deactivate')
        self.get_logger().info('inactive: heater off')
        self.lifecycle_state = 'inactive'
        return TransitionCallbackReturn.SUCCESS

    @_said
    def on_cleanup(self, state):
        """Heater off, close the port: SUCCESS -> unconfigured."""
        self._release('cleanup')
        return TransitionCallbackReturn.SUCCESS

    @_said
    def on_shutdown(self, state):
        """Heater off, close the port: SUCCESS -> finalized."""
        self._release('shutdown')
        self.lifecycle_state = 'finalized'
        return TransitionCallbackReturn.SUCCESS

    @_said
    def on_error(self, state):
        """Heater off, close the port: SUCCESS -> unconfigured (configure may be retried)."""
        self._release('error')
        return TransitionCallbackReturn.SUCCESS

    def heater_off_and_close(self):
        """Command the safe state on the way out (main's finally): heater off, then close."""
        self._release('exit')

    def _heater_off(self, why):
        if self.hardware is not None and not self.hardware.disable():
            self.get_logger().warning(f'{why}: the MCU did not confirm heater off; its '
                                      'watchdog cuts the heater')

    def _release(self, why):
        hardware, self.hardware = self.hardware, None
        if hardware is not None:
            confirmed = hardware.close()
            if why and confirmed:
                self.get_logger().info(f'{why}: heater off, port closed')
            elif why:
                self.get_logger().warning(f'{why}: port closed; the MCU did not confirm heater '
                                          'off, its watchdog cuts the heater')
        for pub in (self.joint_pub, self.state_pub):
            if pub is not None:
                self.destroy_publisher(pub)
        self.joint_pub = self.state_pub = None
        self.lifecycle_state = 'unconfigured'

    # ---- data path

    def _on_heater_command(self, msg):
        hardware = self.hardware
        if hardware is None:
            return
        duty, refused = conversions.heater_duty_or_off(msg, self.get_logger())
        self.commands_refused[0] += refused
        hardware.command(duty)
        source_ns = conversions.time_to_ns(msg.source_stamp)
        if source_ns:
            self.command_latency[0] = max(0.0, (self.get_clock().now().nanoseconds - source_ns)
                                          * 1e-9) + hardware.serial_latency

    def _on_heater_commands(self, msg):
        """A HeaterCommandArray: the entries of this node's joints, others ignored."""
        hardware = self.hardware
        if hardware is None:
            return
        duties, refused = conversions.heater_duties_from_ros(msg, self.joint_names)
        if not duties:
            return
        for name, reason in refused:
            self.get_logger().warning(f'{reason}; heater of {name!r} off',
                                      throttle_duration_sec=1.0)
            self.commands_refused[self._index[name]] += 1
        channels = {self._index[name]: duty for name, duty in duties.items()}
        hardware.command_channels(channels)
        source_ns = conversions.time_to_ns(msg.source_stamp)
        if source_ns:
            latency = max(0.0, (self.get_clock().now().nanoseconds - source_ns) * 1e-9) \
                + hardware.serial_latency
            for index in channels:
                self.command_latency[index] = latency

    def _publish_sample(self, sample):
        """From the serial reader thread, once per FEEDBACK frame."""
        if not self.context.ok() or self.state_pub is None:
            return
        cfg = self.parameters.config
        stamp_ns = self.get_clock().now().nanoseconds
        if sample.feedback is not None and sample.position == sample.position:   # not NaN
            self.joint_pub.publish(conversions.joint_state_to_ros(
                cfg.joint_name, stamp_ns, sample.position, sample.velocity))
        self.state_pub.publish(conversions.servo_sample_to_ros(cfg.joint_name, stamp_ns,
                                                               sample, self.command_latency[0]))

    def _publish_samples(self, samples):
        """From the serial reader thread, once per FEEDBACK frame: every joint's sample.

        joint_states carries the joints with an angle: calibrated, from a frame (not the
        LINK_LOST notice) and with a potentiometer that reads (an open or shorted one's angle
        is meaningless, so that joint's feedback stops and its controller cuts its heater).
        """
        if not self.context.ok() or self.state_pub is None:
            return
        stamp_ns = self.get_clock().now().nanoseconds
        names, positions, velocities = [], [], []
        for name, sample in zip(self.joint_names, samples):
            if (sample.feedback is not None and sample.position == sample.position
                    and not sample.fault_flags & POT_FAULTS):
                names.append(name)
                positions.append(sample.position)
                velocities.append(sample.velocity)
        if names:
            self.joint_pub.publish(conversions.joint_states_to_ros(names, stamp_ns, positions,
                                                                   velocities))
        self.state_pub.publish(conversions.servo_samples_to_ros(
            self.joint_names, stamp_ns, samples, self.command_latency))

    def _on_link_event(self, level, text):
        # Not throttled: the link reports transitions only, never once per frame. One call
        # per severity: rclpy refuses a call site whose severity changes.
        if level == 'info':
            self.get_logger().info(text)
        elif level == 'warn':
            self.get_logger().warning(text)
        else:
            self.get_logger().error(text)

    def publish_diagnostics(self):
        cfg = self.parameters.config
        hardware = self.hardware
        health = hardware.health() if hardware is not None else None
        statuses = [self._link_status(cfg, health)]
        if self.several:
            statuses += [self._joint_status(cfg, i, health) for i in range(len(cfg.joints))]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = statuses
        self.diagnostics_pub.publish(array)

    def _joint_status(self, cfg, index, health):
        """One joint's (one channel's) status: its calibration, faults, duties, commands."""
        channel = cfg.link.channels[index]
        values = {'channel': index, 'lifecycle state': self.lifecycle_state,
                  'heater commands refused': self.commands_refused[index]}
        values.update(conversions.channel_config_values(channel))
        level, message = 'ok', 'port closed'
        if not channel.calibration.is_calibrated:
            level, message = 'warn', 'not calibrated'
        if health is not None:
            values.update(conversions.channel_health_values(health.channels[index]))
            level, message = assess_channel(health.channels[index], channel, health)
        level = {'ok': DiagnosticStatus.OK, 'warn': DiagnosticStatus.WARN}.get(
            level, DiagnosticStatus.ERROR)
        return conversions.diagnostic_status(
            f'{self.get_fully_qualified_name()}: hardware interface: joint {channel.joint}',
            f'{cfg.link.port} channel {index}', level, f'{self.lifecycle_state}: {message}',
            values)

    def _link_status(self, cfg, health):
        """The board's status: the link; in the single-joint form also the one joint's."""
        values = {'lifecycle state': self.lifecycle_state,
                  'calibrated': all(c.calibration.is_calibrated for c in cfg.link.channels),
                  'heater commands refused': sum(self.commands_refused),
                  'lifecycle transitions refused': self.transitions_refused}
        if self.several:
            values['joints'] = ' '.join(cfg.joints)
        else:
            values.update({
                'calibration zero (counts)': cfg.link.calibration.zero_counts,
                'calibration gain (counts/rad)': cfg.link.calibration.counts_per_radian,
                'calibration direction': cfg.link.calibration.direction,
                'thermal limit (K above ambient)': cfg.link.thermal_limit,
                'duty max': cfg.link.duty_max})
        level, message = 'ok', 'port closed'
        if health is not None:
            values.update(conversions.board_health_values(health) if self.several
                          else conversions.link_health_values(health))
            values.update({
                'stale feedback dropped (MCU clock)': health.stale_feedback,
                'stale frames dropped (sequence)': health.stale_frames,
                'feedback age (ms)': 1e3 * health.feedback_age,
                'MCU watchdog trips during link outages': health.outage_watchdog_trips})
            if self.several:
                values.update({'MCU heater channels': health.mcu_channels,
                               'FEEDBACK_N frames corrected (FEC)': health.fec_corrected})
                level, message = assess(health, cfg.link, board_only=True)
            else:
                level, message = assess(health, cfg.link)
        if level == 'ok' and not values['calibrated']:
            level, message = 'warn', 'not calibrated'
        level = {'ok': DiagnosticStatus.OK, 'warn': DiagnosticStatus.WARN}.get(
            level, DiagnosticStatus.ERROR)
        return conversions.diagnostic_status(
            f'{self.get_fully_qualified_name()}: hardware interface', cfg.link.port, level,
            f'{self.lifecycle_state}: {message}', values)


def spin(node):
    if node.get_parameter('autostart').value:
        node.autostart()
    spin_ticked(node, node.parameters.config.diagnostics_period, node.publish_diagnostics,
                [node.heater_sub])


def main(args=None):
    # heater_off_and_close first on the way out: duty 0 and heater disabled on the link.
    run_node('hardware_interface', HardwareInterfaceNode, spin,
             lambda node: node.heater_off_and_close(), args=args)


if __name__ == '__main__':
    main()
