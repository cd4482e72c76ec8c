"""The `controller` node: second-order sliding-mode (or PID) position control of one servo.

Subscribes ``joint_command`` (sensor_msgs/JointState; the entry named ``joint_name``),
``joint_states`` and ``servo/state`` (for the measured supply voltage); publishes
``servo/heater_command``, ``controller/state`` and ``/diagnostics``; serves ``~/enable``
(std_srvs/SetBool). The law runs once per ``joint_states`` message, so the heater command
follows the measurement it answers with the least delay. A command stamped ahead of the latest
joint_states takes effect at its stamp (core.control.command_schedule, which also says what a newer
command does to held ones). A joint_states position the sensor cannot read is refused; a law
whose state turns non-finite is restarted and reported (ERROR); full duty without progress
stalls the servo to duty 0 (core.control.supervisor).
"""

from dataclasses import dataclass
import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from bowden_servo_msgs.msg import ControllerState, HeaterCommand, ServoState

from bowden_servo_ros.core.control.command_schedule import CommandSchedule
from bowden_servo_ros.core.control.laws import ALGORITHMS, ControllerConfig, make_controller
from bowden_servo_ros.core.errors import BowdenServoError, ParameterError
from bowden_servo_ros.core.model.plant import PlantParameters, PotentiometerParameters, \
    reachable_stroke
from bowden_servo_ros.core.control.supervisor import Mode, Supervisor, SupervisorConfig, \
    TIMEOUT_ACTIONS
from bowden_servo_ros.ros import conversions
from bowden_servo_ros.ros.node_main import run_node
from bowden_servo_ros.ros.endpoints import publisher, subscription
from bowden_servo_ros.ros.parameters import ParameterSpec, ParameterTable, grouped, \
    joint_name_spec
from bowden_servo_ros.ros.plant_parameters import DESIGN_MODEL, plant_specs, potentiometer_specs
from bowden_servo_ros.ros.spinning import spin_ticked

# s: the largest heating lag of the robustness cases (bench_robustness.py), the design's default.
HEATING_LAG_BUDGET = 0.1
# How long the last heater command of duty 0 waits for its subscribers' acknowledgement, s.
HEATER_OFF_ACK_TIMEOUT = 0.5
# servo/state's supply above it is not a reading: the MCU's divider reads at most 28.5 V
# (firmware/PROTOCOL.md); the margin is for other hardware.
MAX_SUPPLY_VOLTAGE = 60.0

SPECS = [
    joint_name_spec(),
    ParameterSpec('algorithm', 'smc', 'Control law', choices=ALGORITHMS),
    ParameterSpec('control_rate', 200.0, 'Nominal rate of joint_states the design assumes',
                  'Hz', 1.0, 1000.0, read_only=True),
    ParameterSpec('duty_max', 1.0, 'Ceiling of the heater duty the law may ask for', '1',
                  0.01, 1.0),
    ParameterSpec('limits.position_min', math.radians(-45.0), 'Lowest accepted reference; '
                  'within the reachable stroke of model.*', 'rad', -math.pi, math.pi),
    ParameterSpec('limits.position_max', math.radians(40.0), 'Highest accepted reference; '
                  'within the reachable stroke of model.*', 'rad', -math.pi, math.pi),
    ParameterSpec('stall_timeout', 10.0, 'Full duty without progress towards the target for '
                  'this long stalls the servo: duty 0 until a new command', 's', 1.0, 60.0),
    ParameterSpec('stall_progress', math.radians(0.5), 'Decrease of the error that counts as '
                  'progress for the stall guard', 'rad', 0.001, 0.2),
    ParameterSpec('command_timeout', 1.0, 'Age of the last joint_command after which the '
                  'timeout action applies; 0 = never', 's', 0.0, 3600.0),
    ParameterSpec('command_timeout_action', 'relax', 'On command timeout: relax = duty 0, '
                  'hold = keep the last reference', choices=TIMEOUT_ACTIONS),
    # Five periods of the slowest feedback rate (10 Hz): longer only delays the safe state.
    ParameterSpec('feedback_timeout', 0.1, 'Age of the last joint_states after which the '
                  'heater is turned off', 's', 0.001, 0.5),
    ParameterSpec('start_enabled', True, 'Enabled at start (else wait for ~/enable)',
                  read_only=True),
    ParameterSpec('gains.rate_loop_gain', 1.0, 'Gamma: loop gain of the rate feedback on the '
                  'LPV peak-gain snapshot', '1', 0.01, 4.0),
    ParameterSpec('gains.sliding_bandwidth', 0.0, 'alpha, sliding bandwidth; 0 = from the LPV '
                  'design (lpv_table)', '1/s', 0.0, 100.0),
    ParameterSpec('gains.reaching_bandwidth', 0.0, 'Slope of the sliding surface beyond its '
                  'knee; 0 = from the LPV design (1 / stop delay)', '1/s', 0.0, 1000.0),
    ParameterSpec('gains.fast_root', 0.0, 'gamma, fast root of the sliding surface; 0 = from '
                  'the LPV design', '1/s', 0.0, 1000.0),
    ParameterSpec('gains.observer_bandwidth', 0.0, 'Poles of the rate observer; 0 = from the '
                  'LPV design', 'rad/s', 0.0, 3000.0),
    ParameterSpec('gains.dead_zone', -1.0, 'No integration inside it; < 0 = one ADC count '
                  'or 3 noise sd', 'rad', -1.0, 0.2),
    ParameterSpec('gains.reversal_dead_zone', -1.0, 'Overshoots below it are accepted; '
                  '< 0 = 3 ADC counts', 'rad', -1.0, 0.2),
    ParameterSpec('gains.reference_feedforward', True, 'Use the reference rate in the error '
                  'rate'),
    ParameterSpec('gains.pid_kp', 0.0, 'PID proportional gain; 0 = SIMC design', 'W/rad',
                  0.0, 1e4),
    ParameterSpec('gains.pid_ti', 0.0, 'PID integral time; 0 = SIMC design', 's', 0.0, 1e3),
    ParameterSpec('gains.pid_td', 0.0, 'PID derivative time; 0 = SIMC design', 's', 0.0, 1e2),
    # The design's budget for heating lag the design model does not have: the truth plant's
    # wire heats ahead of its tube, and the robustness cases add 30-100 ms (README, "Robustness").
    ParameterSpec('gains.heating_lag', HEATING_LAG_BUDGET, 'Heating lag the design model does '
                  'not have, budgeted in the stop delay of the sliding surface (SMC); 0 = none',
                  's', 0.0, 1.0),
    # The hold band (issue 11 part 4): a servo's dead band, so a hold does not hunt through
    # the hysteresis gap (core.control.laws, "Hold band").
    ParameterSpec('gains.hold_band', -1.0, 'Within it of a still reference, at rest, the heater '
                  'power is frozen (both laws); left at 6 ADC counts or twice it; < 0 = 1.5 '
                  'ADC counts, 0 = off', 'rad', -1.0, 0.1),
    ParameterSpec('assumed_latency', 0.005, 'Transport latency of the loop assumed until '
                  'servo/state reports one (command_latency); the sliding surface is scheduled '
                  'on it', 's', 0.0, 1.0),
    ParameterSpec('max_update_gap', 0.5, 'A longer gap between measurements restarts the law '
                  'bumplessly', 's', 0.001, 10.0),
    ParameterSpec('min_supply_voltage', 1.0, 'Below it the heater cannot work: duty 0', 'V',
                  0.0, 60.0),
    ParameterSpec('diagnostics_period', 1.0, 'Period of /diagnostics', 's', 0.1, 60.0,
                  read_only=True),
] + plant_specs('model', defaults=DESIGN_MODEL) + potentiometer_specs('potentiometer')


@dataclass(frozen=True)
class ControllerNodeConfig:
    """The controller node's parameters, validated."""

    joint_name: str
    algorithm: str
    diagnostics_period: float
    control: ControllerConfig
    supervisor: SupervisorConfig

    @classmethod
    def from_values(cls, v):
        if not v['joint_name']:
            raise ParameterError('joint_name', v['joint_name'], 'must not be empty')
        gains = grouped(v, 'gains')
        control = ControllerConfig(
            plant=PlantParameters(**grouped(v, 'model')),
            potentiometer=PotentiometerParameters(**grouped(v, 'potentiometer')),
            control_rate_hz=v['control_rate'], duty_max=v['duty_max'],
            rate_loop_gain=gains['rate_loop_gain'],
            sliding_bandwidth_rad_s=gains['sliding_bandwidth'],
            reaching_bandwidth_rad_s=gains['reaching_bandwidth'],
            fast_root_rad_s=gains['fast_root'],
            observer_bandwidth_rad_s=gains['observer_bandwidth'],
            dead_zone_rad=gains['dead_zone'], reversal_dead_zone_rad=gains['reversal_dead_zone'],
            reference_feedforward=gains['reference_feedforward'],
            max_update_gap_s=v['max_update_gap'], min_supply_voltage_v=v['min_supply_voltage'],
            assumed_latency_s=v['assumed_latency'], heating_lag_s=gains['heating_lag'],
            hold_band_rad=gains['hold_band'],
            pid_kp_w_per_rad=gains['pid_kp'], pid_ti_s=gains['pid_ti'], pid_td_s=gains['pid_td'])
        low, high = reachable_stroke(control.plant)
        for name, value in (('limits.position_min', v['limits.position_min']),
                            ('limits.position_max', v['limits.position_max'])):
            if not low <= value <= high:
                raise ParameterError(name, value, f'outside the reachable stroke of the model, '
                                     f'[{low:.4f}, {high:.4f}] rad ([{math.degrees(low):.1f}, '
                                     f'{math.degrees(high):.1f}] deg): the law would hold full '
                                     'duty (or none) for good')
        if not v['limits.position_min'] < v['limits.position_max']:
            raise ParameterError('limits.position_max', v['limits.position_max'],
                                 f'must be above limits.position_min '
                                 f'({v["limits.position_min"]!r})')
        sensor_min, sensor_max = control.potentiometer.angle_range
        supervisor = SupervisorConfig(
            position_min_rad=v['limits.position_min'], position_max_rad=v['limits.position_max'],
            command_timeout_s=v['command_timeout'],
            command_timeout_action=v['command_timeout_action'],
            feedback_timeout_s=v['feedback_timeout'], start_enabled=v['start_enabled'],
            feedback_min_rad=sensor_min, feedback_max_rad=sensor_max,
            stall_timeout_s=v['stall_timeout'], stall_progress_rad=v['stall_progress'])
        return cls(joint_name=v['joint_name'], algorithm=v['algorithm'],
                   diagnostics_period=v['diagnostics_period'], control=control,
                   supervisor=supervisor)


class ControllerNode(Node):
    """Position control of one servo, on the topics of the contract."""

    # Period (s) of the check that turns the heater off when joint_states stop.
    WATCHDOG_PERIOD = 0.02

    def __init__(self):
        super().__init__('controller')
        self.parameters = ParameterTable(self, SPECS, ControllerNodeConfig.from_values,
                                         self._apply_config)
        cfg = self.parameters.config
        self.supervisor = Supervisor(cfg.supervisor)
        self.controller = make_controller(cfg.algorithm, cfg.control)
        self.supply_voltage = cfg.control.plant.supply_voltage  # until servo/state tells
        self.position = math.nan
        self.refused = 0
        self.feedback_refused = 0
        self.law_resets = 0          # of every law this node ran
        self.reported_resets = 0     # law_resets at the last /diagnostics
        self.last_state = None
        self.schedule = CommandSchedule()
        self.feedback_ns = None     # stamp of the latest joint_states

        self.heater_pub = publisher(self, HeaterCommand, 'servo/heater_command', 10)
        self.state_pub = publisher(self, ControllerState, 'controller/state', 10)
        self.diagnostics_pub = publisher(self, DiagnosticArray, '/diagnostics', 10)
        self.fast_subscriptions = [
            subscription(self, JointState, 'joint_states', self._on_joint_states,
                         qos_profile_sensor_data),
            subscription(self, JointState, 'joint_command', self._on_joint_command, 10),
            subscription(self, ServoState, 'servo/state', self._on_servo_state, 10),
        ]
        self.create_service(SetBool, '~/enable', self._on_enable)
        self.create_timer(cfg.diagnostics_period, self._publish_diagnostics)
        self.get_logger().info(f'{cfg.algorithm} control of joint {cfg.joint_name!r}: '
                               f'{self.controller.describe()}')

    def _now_ns(self):
        clock = self.get_clock()
        now_ns = clock.now().nanoseconds
        # On sim time the /clock message of a tick may be taken after that tick's joint_states;
        # the feedback's stamp is then the newer sim time, and stamps stay the same run to run.
        if self.feedback_ns is not None and clock.ros_time_is_active:
            now_ns = max(now_ns, self.feedback_ns)
        return now_ns

    def _now(self):
        return self._now_ns() * 1e-9

    def _apply_config(self, cfg):
        self.supervisor.config = cfg.supervisor
        self.controller = make_controller(cfg.algorithm, cfg.control)
        if math.isfinite(self.position):
            self.controller.reset(self.position, self._now())
        self.get_logger().info(f'parameters changed: {cfg.algorithm}, '
                               f'{self.controller.describe()}')

    def _on_joint_command(self, msg):
        cfg = self.parameters.config
        try:
            position = self.supervisor.validate(
                conversions.joint_position_from_ros(msg, cfg.joint_name))
            stamp_ns = conversions.stamp_to_ns(msg.header.stamp, 'joint_command')
            if not self.schedule.hold(stamp_ns, position, self.feedback_ns):
                self.supervisor.command(position, self._now())
        except BowdenServoError as error:
            self.refused += 1
            self.get_logger().warn(f'{error}; keeping the previous command',
                                   throttle_duration_sec=1.0)

    def _on_servo_state(self, msg):
        voltage = msg.supply_voltage
        if not (math.isfinite(voltage) and 0.0 <= voltage <= MAX_SUPPLY_VOLTAGE):
            self.get_logger().warn(f'servo/state refused: supply_voltage {voltage} V is not in '
                                   f'[0, {MAX_SUPPLY_VOLTAGE:g}] V; keeping '
                                   f'{self.supply_voltage:.3g} V', throttle_duration_sec=1.0)
            return
        self.supply_voltage = voltage
        self.controller.observe_latency(msg.command_latency, self._now())

    def _on_joint_states(self, msg):
        cfg = self.parameters.config
        try:
            position = self.supervisor.check_feedback(
                conversions.joint_position_from_ros(msg, cfg.joint_name, 'joint_states'))
            stamp_ns = conversions.stamp_to_ns(msg.header.stamp, 'joint_states')
        except BowdenServoError as error:
            # Nothing of it is used: without sound feedback the feedback timeout turns it off.
            self.feedback_refused += 1
            self.get_logger().warn(f'{error}; measurement ignored', throttle_duration_sec=1.0)
            return
        self.feedback_ns = stamp_ns
        now = self._now()
        self.position = position
        for reference in self.schedule.due(self.feedback_ns):
            try:   # checked again: the limits may have changed while it was held
                self.supervisor.command(reference, now)
            except BowdenServoError as error:
                self.refused += 1
                self.get_logger().warn(f'held {error}; keeping the previous command',
                                       throttle_duration_sec=1.0)
        self.supervisor.feedback(now)
        self._control(now, position, self.feedback_ns)

    def _control(self, now, position, source_ns):
        """One step: the supervisor decides, the law runs or duty 0 goes out."""
        decision = self.supervisor.step(now)
        out = None
        if decision.run_controller:
            if decision.reset_controller:
                self.controller.reset(position, source_ns * 1e-9)
            resets = self.controller.law_resets
            out = self.controller.update(source_ns * 1e-9, position, decision.reference,
                                         self.supply_voltage)
            if self.controller.law_resets != resets:
                self.law_resets += 1
                self.get_logger().error(
                    f'the {self.parameters.config.algorithm} law\'s state became non-finite at '
                    f'position {position:.6g} rad: duty 0, law restarted from the last sound '
                    f'measurement ({self.law_resets} so far)', throttle_duration_sec=1.0)
            stalls = self.supervisor.stall.count
            if self.supervisor.observe(now, out.error, out.duty,
                                       self.parameters.config.control.duty_max):
                out = None
                if self.supervisor.stall.count != stalls:
                    self.get_logger().error(self.supervisor.stall.reason())
        duty = out.duty if out is not None else 0.0
        stamp_ns = self._now_ns()
        self.heater_pub.publish(conversions.heater_command_to_ros(stamp_ns, duty, source_ns))
        self.last_state = conversions.controller_state_to_ros(
            self.parameters.config.joint_name, self.parameters.config.algorithm, stamp_ns,
            decision.mode.value, position, out, decision.reference)
        self.state_pub.publish(self.last_state)

    def watchdog(self):
        """Turn the heater off when joint_states have stopped (no message drives _control)."""
        now = self._now()
        if self.supervisor.step(now).mode == Mode.FAULT and math.isfinite(self.position):
            self._control(now, self.position, 0)

    def _on_enable(self, request, response):
        now = self._now()
        if request.data:
            self.supervisor.enable(now)
        else:
            self.supervisor.disable(now)
            self.schedule.clear()
        response.success = True
        response.message = 'enabled' if request.data else 'disabled: heater off'
        self.get_logger().info(response.message)
        if not request.data and math.isfinite(self.position):
            self._control(now, self.position, 0)
        return response

    def _publish_diagnostics(self):
        cfg = self.parameters.config
        mode = self.supervisor.mode
        message = mode.name.lower() if mode != Mode.FAULT else self.supervisor.reason
        level = DiagnosticStatus.ERROR if mode == Mode.FAULT else DiagnosticStatus.OK
        new_resets = self.law_resets - self.reported_resets
        self.reported_resets = self.law_resets
        if new_resets:
            level = DiagnosticStatus.ERROR
            message = (f'law restarted: its state became non-finite ({new_resets} times since '
                       f'the last report); {message}')
        s = self.last_state
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [conversions.diagnostic_status(
            f'{self.get_fully_qualified_name()}: position control', cfg.joint_name, level,
            message, {
                'algorithm': cfg.algorithm,
                'reference (rad)': s.reference if s else math.nan,
                'position (rad)': self.position,
                'error (rad)': s.error if s else math.nan,
                'duty': s.duty if s else 0.0,
                'saturated': s.saturated if s else False,
                'supply voltage (V)': self.supply_voltage,
                'loop latency (s)': self.controller.latency.value,
                'commands refused': self.refused,
                'joint_states refused': self.feedback_refused,
                'commands held': len(self.schedule),
                'commands dropped (schedule full)': self.schedule.dropped,
                'held commands replaced': self.schedule.replaced,
                'law resets (non-finite state)': self.law_resets,
                'stalls': self.supervisor.stall.count,
            })]
        self.diagnostics_pub.publish(array)


def heater_off(node):
    """The safe state on the way out: one last heater command of duty 0, acknowledged."""
    if rclpy.ok():
        node.heater_pub.publish(conversions.heater_command_to_ros(
            node.get_clock().now().nanoseconds, 0.0))
        # Destroying the publisher at once could drop it; the hardware interface's own command
        # timeout is the backstop if no subscriber acknowledges.
        node.heater_pub.wait_for_all_acked(Duration(seconds=HEATER_OFF_ACK_TIMEOUT))


def main(args=None):
    run_node('controller', ControllerNode,
             lambda node: spin_ticked(node, node.WATCHDOG_PERIOD, node.watchdog,
                                      node.fast_subscriptions), heater_off, args=args)


if __name__ == '__main__':
    main()
