"""The `excite` node: a safe open-loop identification experiment that leaves a bag.

Drives ``servo/heater_command`` with `core.ident.excitation`'s program (rest, heating steps and
cool-downs, reversals, a pseudo-random segment, cool-down) and records what a fit needs to the
bag folder ``output`` with the project's writer: ``joint_states``, ``servo/state``, its own
``servo/heater_command`` and, when a simulator publishes it, ``simulator/truth`` (the check of a
fit on a simulated device). It answers each ``joint_states`` with one heater command carrying
that message's stamp as ``source_stamp``, as the controller does: against
``simulator -p lockstep:=true`` on sim time it runs as fast as the simulation, against
``hardware_interface`` in real time.

It ends by itself: at the end of the program with the heater off (exit status 0), or at once on
a fault, heater off (status 1, the reason logged): a fault flag that servo/state raises after
the start (THERMAL_BUDGET_SPENT, a potentiometer fault, OVER_TEMPERATURE, LINK_LOST, a reset)
or a heater it reports disabled, ``joint_states`` that stop for ``feedback_timeout`` or that
the sensor cannot give, a supply below ``min_supply_voltage``. SIGINT stops it the same way.
The bag is closed in every case; what was recorded stays.
"""

from dataclasses import dataclass
import math
import pathlib
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data, QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import HeaterCommand, PlantTruth, ServoState

from bowden_servo_ros.core.bags import bag
from bowden_servo_ros.core.errors import BagError, BowdenServoError, ExperimentError, \
    ParameterError
from bowden_servo_ros.core.ident.excitation import Excitation, ExcitationConfig, Phase
from bowden_servo_ros.core.model.plant import PlantParameters, PotentiometerParameters
from bowden_servo_ros.ros import conversions
from bowden_servo_ros.ros.bag_topics import topic_info
from bowden_servo_ros.ros.endpoints import JOINT_STATES_QOS, publisher, subscription
from bowden_servo_ros.ros.node_main import run_node
from bowden_servo_ros.ros.parameters import ParameterSpec, ParameterTable, grouped, \
    joint_name_spec
from bowden_servo_ros.ros.plant_parameters import DESIGN_MODEL, plant_specs, potentiometer_specs
from bowden_servo_ros.ros.spinning import spin_ticked

# servo/state faults that end the experiment once raised after its start. Not the duty cap
# (a lower cap of the hardware's is no danger, only a smaller excitation) nor a watchdog trip
# on its own: a command that came late left the heater off for a while, which the recorded
# duty_applied shows; a watchdog that latches disables the heater (heater_enabled false),
# and that ends it.
FATAL_FAULTS = (ServoState.FAULT_THERMAL_BUDGET_SPENT | ServoState.FAULT_POTENTIOMETER_OPEN
                | ServoState.FAULT_POTENTIOMETER_SHORTED | ServoState.FAULT_RESET
                | ServoState.FAULT_OVER_TEMPERATURE | ServoState.FAULT_LINK_LOST)
HEATER_OFF_ACK_TIMEOUT = 0.5   # s, as the controller's last command waits
WATCHDOG_PERIOD = 0.02         # s between checks that joint_states still come
# What is recorded, with the QoS the stack's publishers offer it with (the topic contract).
DEFAULT_QOS = QoSProfile(depth=10)
HEATER_COMMAND = 'servo/heater_command'
RECORDED = (('joint_states', 'sensor_msgs/msg/JointState', JointState, JOINT_STATES_QOS),
            ('servo/state', 'bowden_servo_msgs/msg/ServoState', ServoState, DEFAULT_QOS),
            ('simulator/truth', 'bowden_servo_msgs/msg/PlantTruth', PlantTruth, DEFAULT_QOS),
            (HEATER_COMMAND, 'bowden_servo_msgs/msg/HeaterCommand', HeaterCommand, DEFAULT_QOS))

SPECS = [
    joint_name_spec(),
    ParameterSpec('duration', 300.0, 'Length of the program (the fit of a 5-minute bag is the '
                  'one measured)', 's', 60.0, 86400.0, read_only=True),
    ParameterSpec('seed', 1, 'Seed of the pseudo-random segment', '', 0, 2 ** 31 - 1,
                  read_only=True),
    ParameterSpec('duty_max', 1.0, 'Ceiling of the heater duty the program may send', '1',
                  0.01, 1.0, read_only=True),
    ParameterSpec('output', '', 'Bag directory to create (must not exist or be empty); empty = '
                  'excite_YYYY_MM_DD-HH_MM_SS in the working directory', read_only=True),
    ParameterSpec('limits.position_min', DESIGN_MODEL.angle_at_rest, 'Bottom of the stroke '
                  'window the program may use', 'rad', -math.pi, math.pi, read_only=True),
    ParameterSpec('limits.position_max', math.radians(40.0), 'Top of the stroke window: the '
                  'heater is off within position_margin of it', 'rad', -math.pi, math.pi,
                  read_only=True),
    ParameterSpec('position_margin', math.radians(3.0), 'Back-off band below '
                  'limits.position_max (heater off there until twice it below)', 'rad', 0.001,
                  0.5, read_only=True),
    ParameterSpec('temperature_limit', 110.0, 'Wire temperature the highest power would give '
                  'in the steady state (model.*): the power cap', 'degC', 30.0, 200.0,
                  read_only=True),
    ParameterSpec('feedback_timeout', 0.5, 'joint_states older than this end the experiment '
                  '(heater off)', 's', 0.01, 10.0, read_only=True),
    ParameterSpec('min_supply_voltage', 1.0, 'A lower supply ends the experiment', 'V', 0.0,
                  60.0, read_only=True),
] + plant_specs('model', defaults=DESIGN_MODEL) + potentiometer_specs('potentiometer')


@dataclass(frozen=True)
class ExciteConfig:
    joint_name: str
    output: str
    feedback_timeout: float
    excitation: ExcitationConfig
    model: PlantParameters
    potentiometer: PotentiometerParameters

    @classmethod
    def from_values(cls, v):
        if not v['joint_name']:
            raise ParameterError('joint_name', v['joint_name'], 'must not be empty')
        excitation = ExcitationConfig(
            duration=v['duration'], seed=v['seed'], duty_max=v['duty_max'],
            position_min=v['limits.position_min'], position_max=v['limits.position_max'],
            position_margin=v['position_margin'], temperature_limit=v['temperature_limit'],
            min_supply_voltage=v['min_supply_voltage'])
        return cls(joint_name=v['joint_name'], output=v['output'],
                   feedback_timeout=v['feedback_timeout'], excitation=excitation,
                   model=PlantParameters(**grouped(v, 'model')),
                   potentiometer=PotentiometerParameters(**grouped(v, 'potentiometer')))


def default_output():
    return time.strftime('excite_%Y_%m_%d-%H_%M_%S')


class ExciteNode(Node):
    """The identification experiment on the topics of the contract."""

    def __init__(self):
        super().__init__('excite')
        self.parameters = ParameterTable(self, SPECS, ExciteConfig.from_values)
        cfg = self.parameters.config
        self.excitation = Excitation(cfg.excitation, cfg.model)
        self.sensor_min, self.sensor_max = cfg.potentiometer.angle_range
        self.supply_voltage = math.nan    # until servo/state tells
        self.faults_at_start = None       # servo/state's flags when the program started
        self.feedback_ns = None
        self.fault_logged = False
        self.heater_was_enabled = False
        self.heater_pub = publisher(self, HeaterCommand, HEATER_COMMAND, DEFAULT_QOS)
        self.diagnostics_pub = publisher(self, DiagnosticArray, '/diagnostics', 10)
        self.output = pathlib.Path(cfg.output or default_output()).absolute()
        self.writer = bag.BagWriter(self.output, bag.BagWriterConfig())
        # Every topic up front: reading schemas at the first message would stall the answer.
        self.topics = {name: self.writer.add_topic(topic_info(
            self.resolve_topic_name(name), type_name, (offered,)))
            for name, type_name, _, offered in RECORDED}
        self.fast_subscriptions = [
            subscription(self, msg_type, name, self._receiver(name, msg_type),
                         qos_profile_sensor_data if name == 'joint_states' else DEFAULT_QOS,
                         raw=True)
            for name, _, msg_type, _ in RECORDED if name != HEATER_COMMAND]
        self.create_timer(1.0, self._publish_diagnostics)
        p = self.excitation.program
        self.get_logger().info(
            f'excitation of joint {cfg.joint_name!r} for {p.duration:.0f} s (seed '
            f'{cfg.excitation.seed}): P_top {p.top_power:.2f} W, cap {p.max_power:.2f} W '
            f'({cfg.excitation.temperature_limit:g} C), time constant {p.time_constant:.1f} s; '
            f'recording to {self.output}')

    # -- recording ---------------------------------------------------------------------------
    def _now_ns(self):
        clock = self.get_clock()
        now_ns = clock.now().nanoseconds
        if self.feedback_ns is not None and clock.ros_time_is_active:
            now_ns = max(now_ns, self.feedback_ns)
        return now_ns

    def _record(self, name, data):
        if not self.writer.closed:
            self.writer.write(self.topics[name], self._now_ns(), data)
            self.writer.poll()

    def _receiver(self, name, msg_type):
        """The callback of a raw subscription: record the bytes, then act on the message."""
        handler = {'joint_states': self._on_joint_states,
                   'servo/state': self._on_servo_state}.get(name)

        def receive(data):
            self._record(name, data)
            if handler is not None:
                handler(deserialize_message(data, msg_type))
        return receive

    # -- the experiment ---------------------------------------------------------------------
    def _on_servo_state(self, msg):
        self.supply_voltage = msg.supply_voltage
        if self.excitation.phase not in (Phase.RUNNING, Phase.BACKING_OFF):
            return
        if self.faults_at_start is None:
            self.faults_at_start = msg.fault_flags
        new = msg.fault_flags & FATAL_FAULTS & ~self.faults_at_start
        # LINK_LOST and the heater cuts count even if they were already set at the start.
        now = msg.fault_flags & (ServoState.FAULT_LINK_LOST | ServoState.FAULT_OVER_TEMPERATURE
                                 | ServoState.FAULT_THERMAL_BUDGET_SPENT)
        if new or now:
            self._fault(f'servo/state raised fault flags 0x{(new | now):02x}')
        elif msg.heater_enabled:
            self.heater_was_enabled = True
        elif self.heater_was_enabled:
            self._fault('servo/state reports the heater disabled')

    def _on_joint_states(self, msg):
        cfg = self.parameters.config
        try:
            position = conversions.joint_position_from_ros(msg, cfg.joint_name, 'joint_states')
            stamp_ns = conversions.stamp_to_ns(msg.header.stamp, 'joint_states')
            if not self.sensor_min <= position <= self.sensor_max:
                raise ExperimentError(f'joint_states position {position!r} rad is outside what '
                                      f'the potentiometer reads')
        except BowdenServoError as error:
            self._fault(f'{error}')
            return
        self.feedback_ns = stamp_ns
        if math.isnan(self.supply_voltage):   # no servo/state yet: the program waits, heater off
            self._command(0.0, stamp_ns)
            return
        step = self.excitation.update(stamp_ns * 1e-9, position, self.supply_voltage)
        if self.excitation.phase == Phase.FAULT:   # the program's own checks (supply, time)
            self._log_fault()
        self._command(step.duty, stamp_ns)

    def _command(self, duty, source_ns):
        msg = conversions.heater_command_to_ros(self._now_ns(), duty, source_ns)
        self.heater_pub.publish(msg)
        self._record(HEATER_COMMAND, serialize_message(msg))

    def _fault(self, reason):
        if self.excitation.finished:
            return
        self.excitation.stop(reason)
        self._log_fault()
        self._command(0.0, self.feedback_ns or 0)

    def _log_fault(self):
        if not self.fault_logged:
            self.fault_logged = True
            self.get_logger().error(f'excitation stopped: {self.excitation.reason}; heater off')

    def watchdog(self):
        """End the experiment when joint_states stop (no message drives the program then)."""
        if self.feedback_ns is None or self.excitation.finished:
            return
        age = self._now_ns() - self.feedback_ns
        if age > self.parameters.config.feedback_timeout * 1e9:
            self._fault(f'no joint_states for {age * 1e-9:.3f} s (feedback_timeout '
                        f'{self.parameters.config.feedback_timeout:g} s)')

    def _publish_diagnostics(self):
        ex = self.excitation
        level = DiagnosticStatus.ERROR if ex.phase == Phase.FAULT else DiagnosticStatus.OK
        t = 0.0 if self.feedback_ns is None else ex.elapsed(self.feedback_ns * 1e-9)
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [conversions.diagnostic_status(
            f'{self.get_fully_qualified_name()}: excitation', self.parameters.config.joint_name,
            level, ex.reason if ex.phase == Phase.FAULT else ex.phase.value, {
                'elapsed (s)': t, 'duration (s)': ex.program.duration,
                'segment': ex.program.piece(t).segment.value, 'backed off': ex.backed_off,
                'supply voltage (V)': self.supply_voltage, 'bag': str(self.output)})]
        self.diagnostics_pub.publish(array)

    def finish(self):
        """Heater off (acknowledged), then close the bag."""
        msg = conversions.heater_command_to_ros(self._now_ns(), 0.0, self.feedback_ns or 0)
        self.heater_pub.publish(msg)
        if not self.writer.closed:
            try:
                self._record(HEATER_COMMAND, serialize_message(msg))
            except BagError as error:
                self.get_logger().error(f'the last heater command was not recorded: {error}')
        self.heater_pub.wait_for_all_acked(Duration(seconds=HEATER_OFF_ACK_TIMEOUT))
        self.writer.close()
        self.get_logger().info(f'bag closed: {self.output}')


def spin(node):
    spin_ticked(node, WATCHDOG_PERIOD, node.watchdog, node.fast_subscriptions,
                until=lambda: node.excitation.finished)
    if node.excitation.phase == Phase.FAULT:
        raise ExperimentError(f'excitation stopped on a fault: {node.excitation.reason}')
    if node.excitation.phase == Phase.DONE:
        node.get_logger().info(f'excitation done ({node.excitation.backed_off} back-offs at '
                               'the top of the stroke)')


def main(args=None):
    run_node('excite', ExciteNode, spin, ExciteNode.finish, args=args)


if __name__ == '__main__':
    main()
