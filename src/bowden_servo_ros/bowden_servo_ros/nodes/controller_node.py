"""The `controller` node: second-order sliding-mode (or PID) position control of servos.

Subscribes ``joint_command`` (sensor_msgs/JointState; the entry named ``joint_name``),
``joint_states``, ``servo/state`` (for the measured supply voltage and the loop's latency) and
``joint_trajectory`` (trajectory_msgs/JointTrajectory); publishes ``servo/heater_command``,
``controller/state`` and ``/diagnostics``; serves ``~/enable`` (std_srvs/SetBool). The law runs
once per ``joint_states`` message, so the heater command follows the measurement it answers
with the least delay. A command stamped ahead of the latest joint_states takes effect at its
stamp (core.control.command_schedule, which also says what a newer command does to held
ones). A joint_states position the sensor cannot read is refused; a law whose state turns
non-finite is restarted and reported (ERROR); full duty without progress stalls the servo to
duty 0 (core.control.supervisor).

With ``joints`` (a list of names) one node controls one servo per joint: each its own law,
supervisor, command schedule, stall guard and parameters (``<joint>.<parameter>`` overrides of
the per-joint ones, ros/joints.py; ``<joint>.model_file`` a fitted file for its model). It
reads any subset of its joints from each joint_command and joint_states message (a set may
span two hardware interfaces), servo/state as ServoStateArray, and answers each joint_states
message with one HeaterCommandArray and one ControllerStateArray of that message's joints
(stamped with its stamp as source_stamp): the same topics, array types. A fault of one joint
(lost feedback, a refused reading, a stall, a law restart) is that joint's: its heater goes
off, the others run on. ~/enable applies to every joint; /diagnostics has one status per joint.

Trajectories (core.control.trajectory): a JointTrajectory naming some of the node's joints is
validated as a whole (a refusal is logged with its reason and counted) and followed from its
header stamp (0: now); a newer one replaces it from its start, joints it does not name keep
their reference, and a joint_command for a joint ends that joint's trajectory. Each step the
trajectory's position is the joint's reference, as a fresh command (so the command timeout
runs from the trajectory's end); its desired velocity is ControllerStateArray's
reference_velocity. A trajectory ends held commands of the joints it names.
"""

from dataclasses import dataclass
import math
from operator import itemgetter

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool
from trajectory_msgs.msg import JointTrajectory
import yaml

from bowden_servo_msgs.msg import ControllerState, ControllerStateArray, HeaterCommand, \
    HeaterCommandArray, ServoState, ServoStateArray

from bowden_servo_ros.core.control.command_schedule import CommandSchedule
from bowden_servo_ros.core.control.laws import ALGORITHMS, ControllerConfig, make_controller
from bowden_servo_ros.core.control.trajectory import Trajectory, TrajectoryFollower
from bowden_servo_ros.core.errors import BowdenServoError, ParameterError
from bowden_servo_ros.core.model.plant import PlantParameters, PotentiometerParameters, \
    reachable_stroke
from bowden_servo_ros.core.control.supervisor import Mode, Supervisor, SupervisorConfig, \
    TIMEOUT_ACTIONS
from bowden_servo_ros.ros import conversions
from bowden_servo_ros.ros.joints import describe_overrides, joint_list, JointSet, \
    joints_spec, per_joint_specs
from bowden_servo_ros.ros.node_main import run_node
from bowden_servo_ros.ros.endpoints import publisher, subscription
from bowden_servo_ros.ros.parameters import parameter_overrides, ParameterSpec, ParameterTable, \
    grouped, joint_name_spec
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
    joints_spec('position controller'),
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
    ParameterSpec('model_file', '', 'A fitted parameter file (identify\'s output) whose '
                  'model.* replace these; empty = none', read_only=True),
] + plant_specs('model', defaults=DESIGN_MODEL) + potentiometer_specs('potentiometer')

# What a joint of a set may have of its own (<joint>.<name>); the rest is node-wide.
PER_JOINT = frozenset(s.name for s in SPECS if s.name.split('.', 1)[0] in (
    'limits', 'gains', 'model', 'potentiometer') or s.name in (
    'algorithm', 'duty_max', 'stall_timeout', 'stall_progress', 'command_timeout',
    'command_timeout_action', 'feedback_timeout', 'assumed_latency', 'max_update_gap',
    'min_supply_voltage', 'model_file'))


def read_model_file(path):
    """The ``model.*`` values of a fitted parameter file ({name: value}, any node key), or
    ParameterError naming ``model_file``."""
    try:
        with open(path, encoding='utf-8') as f:
            tree = yaml.safe_load(f)
    except (OSError, yaml.YAMLError) as error:
        raise ParameterError('model_file', path, f'cannot be read: {error}') from None
    groups = [v['ros__parameters'].get('model') for v in (tree or {}).values()
              if isinstance(v, dict) and isinstance(v.get('ros__parameters'), dict)]
    groups = [g for g in groups if isinstance(g, dict)]
    if not groups:
        raise ParameterError('model_file', path, 'has no ros__parameters.model group')
    known = {s.name: s for s in SPECS if s.name.startswith('model.')}
    out = {}
    for key, value in groups[0].items():
        name = f'model.{key}'
        if name not in known:
            raise ParameterError('model_file', path, f'{name} is not a parameter of the model')
        try:   # the declared type and range, as for a value given with -p
            out[name] = known[name].coerce(value)
        except ParameterError as error:
            raise ParameterError('model_file', path, f'{name}: {error.reason}') from None
    return out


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
        if v['model_file']:
            v = {**v, **read_model_file(v['model_file'])}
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



class ControllerSetConfig(JointSet):
    """The configs of the joints one node controls (`JointSet`)."""

    @classmethod
    def from_values(cls, values):
        return cls.of(values, ControllerNodeConfig.from_values, SPECS, PER_JOINT)


def node_specs(overrides):
    """SPECS with the per-joint ones of ``joints`` given in ``overrides`` (files, -p)."""
    joints = joint_list(overrides.get('joints'), SPECS)
    return list(SPECS) + per_joint_specs(SPECS, joints, overrides, PER_JOINT)


class _Joint:
    """One servo under control: its law, supervisor, command schedule and counters."""

    def __init__(self, cfg, logger):
        self.name = cfg.joint_name
        self.cfg = cfg
        self.logger = logger
        self.supervisor = Supervisor(cfg.supervisor)
        self.controller = make_controller(cfg.algorithm, cfg.control)
        self.supply_voltage = cfg.control.plant.supply_voltage  # until servo/state tells
        self.position = math.nan
        self.refused = 0
        self.feedback_refused = 0
        self.law_resets = 0          # of every law this joint ran
        self.reported_resets = 0     # law_resets at the last /diagnostics
        self.schedule = CommandSchedule()
        self.feedback_ns = None      # stamp of the latest joint_states with this joint
        # The last step: mode, law output (None: duty 0), reference (rad, NaN when the law did
        # not run) and the trajectory's desired velocity (rad/s, 0 for a set-point).
        self.mode = self.supervisor.mode
        self.out = None
        self.reference = math.nan
        self.reference_velocity = 0.0
        self.stepped = False         # whether a step ran at all

    @property
    def duty(self):
        return self.out.duty if self.out is not None else 0.0

    def configure(self, cfg, now):
        self.cfg = cfg
        self.supervisor.config = cfg.supervisor
        self.controller = make_controller(cfg.algorithm, cfg.control)
        if math.isfinite(self.position):
            self.controller.reset(self.position, now)

    def command(self, position, stamp_ns, now):
        """A joint_command's position (rad) for this joint; raises BowdenServoError."""
        position = self.supervisor.validate(position)
        if not self.schedule.hold(stamp_ns, position, self.feedback_ns):
            self.supervisor.command(position, now)

    def refuse(self, reason):
        self.refused += 1
        self.logger.warn(f'{reason}; keeping the previous command of {self.name!r}',
                         throttle_duration_sec=1.0)

    def voltage(self, voltage, latency, now):
        """servo/state's supply (V) and command latency (s) of this joint."""
        if not (math.isfinite(voltage) and 0.0 <= voltage <= MAX_SUPPLY_VOLTAGE):
            self.logger.warn(f'servo/state refused: supply_voltage {voltage} V of '
                             f'{self.name!r} is not in [0, {MAX_SUPPLY_VOLTAGE:g}] V; keeping '
                             f'{self.supply_voltage:.3g} V', throttle_duration_sec=1.0)
            return
        self.supply_voltage = voltage
        self.controller.observe_latency(latency, now)

    def feedback(self, position, stamp_ns, now):
        """A sound joint_states reading (rad) of this joint: the held commands due, then the
        supervisor notes it."""
        self.feedback_ns = stamp_ns
        self.position = position
        for reference in self.schedule.due(stamp_ns):
            try:   # checked again: the limits may have changed while it was held
                self.supervisor.command(reference, now)
            except BowdenServoError as error:
                self.refused += 1
                self.logger.warn(f'held {error}; keeping the previous command of '
                                 f'{self.name!r}', throttle_duration_sec=1.0)
        self.supervisor.feedback(now)

    def control(self, now, position, source_ns):
        """One step: the supervisor decides, the law runs or duty 0 goes out."""
        supervisor, controller = self.supervisor, self.controller
        decision = supervisor.step(now)
        out = None
        if decision.run_controller:
            if decision.reset_controller:
                controller.reset(position, source_ns * 1e-9)
            resets = controller.law_resets
            out = controller.update(source_ns * 1e-9, position, decision.reference,
                                    self.supply_voltage)
            if controller.law_resets != resets:
                self.law_resets += 1
                self.logger.error(
                    f'the {self.cfg.algorithm} law\'s state of {self.name!r} became non-finite '
                    f'at position {position:.6g} rad: duty 0, law restarted from the last sound '
                    f'measurement ({self.law_resets} so far)', throttle_duration_sec=1.0)
            stalls = supervisor.stall.count
            if supervisor.observe(now, out.error, out.duty, self.cfg.control.duty_max):
                out = None
                if supervisor.stall.count != stalls:
                    self.logger.error(f'{self.name}: {supervisor.stall.reason()}')
        self.mode = decision.mode
        self.out = out
        self.reference = decision.reference
        self.stepped = True

    def status(self, node_name, extra):
        """This joint's DiagnosticStatus."""
        mode = self.supervisor.mode
        message = mode.name.lower() if mode != Mode.FAULT else self.supervisor.reason
        level = DiagnosticStatus.ERROR if mode == Mode.FAULT else DiagnosticStatus.OK
        new_resets = self.law_resets - self.reported_resets
        self.reported_resets = self.law_resets
        if new_resets:
            level = DiagnosticStatus.ERROR
            message = (f'law restarted: its state became non-finite ({new_resets} times since '
                       f'the last report); {message}')
        out = self.out
        return conversions.diagnostic_status(
            f'{node_name}: position control', self.name, level, message, {
                'algorithm': self.cfg.algorithm,
                'reference (rad)': self.reference if self.stepped else math.nan,
                'position (rad)': self.position,
                'error (rad)': out.error if out is not None else math.nan,
                'duty': self.duty,
                'saturated': out.saturated if out is not None else False,
                'supply voltage (V)': self.supply_voltage,
                'loop latency (s)': self.controller.latency.value,
                'commands refused': self.refused,
                'joint_states refused': self.feedback_refused,
                'commands held': len(self.schedule),
                'commands dropped (schedule full)': self.schedule.dropped,
                'held commands replaced': self.schedule.replaced,
                'law resets (non-finite state)': self.law_resets,
                'stalls': self.supervisor.stall.count,
                **extra,
            })


class ControllerNode(Node):
    """Position control of one servo, or of one per joint, on the topics of the contract."""

    # Period (s) of the check that turns the heater off when joint_states stop.
    WATCHDOG_PERIOD = 0.02

    def __init__(self):
        super().__init__('controller')
        given = parameter_overrides(self)
        self.parameters = ParameterTable(self, node_specs(given), ControllerSetConfig.from_values,
                                         self._apply_config)
        config = self.parameters.config
        cfg = config.node
        self.arrays = config.arrays
        logger = self.get_logger()
        self.joints = [_Joint(c, logger) for c in config.joints]
        self.joint_names = [j.name for j in self.joints]
        self._index = {name: i for i, name in enumerate(self.joint_names)}
        self.feedback_ns = None     # stamp of the latest joint_states
        self.follower = TrajectoryFollower()
        self.trajectories = 0           # accepted
        self.trajectories_refused = 0
        # joint indices answered -> (HeaterCommandsOut, ControllerStatesOut)
        self._states_out = {}

        if self.arrays:
            self.heater_pub = publisher(self, HeaterCommandArray, 'servo/heater_command', 10)
            self.state_pub = publisher(self, ControllerStateArray, 'controller/state', 10)
        else:
            self.heater_pub = publisher(self, HeaterCommand, 'servo/heater_command', 10)
            self.state_pub = publisher(self, ControllerState, 'controller/state', 10)
        self.diagnostics_pub = publisher(self, DiagnosticArray, '/diagnostics', 10)
        self._joint_states_in = conversions.JointStatesIn()
        self.fast_subscriptions = [
            # Taken raw and read by conversions.JointStatesIn: 6 us for 12 joints against
            # rclpy's 17-25 us, on the way to the heater command.
            subscription(self, JointState, 'joint_states', self._on_joint_states_raw,
                         qos_profile_sensor_data, raw=True),
            subscription(self, JointState, 'joint_command', self._on_joint_command, 10),
            # The array form takes its two fields from the bytes (ServoStateArray converted
            # at ~25 us an entry, ahead of the joint_states taken with it).
            subscription(self, ServoStateArray if self.arrays else ServoState, 'servo/state',
                         self._on_servo_state, 10, raw=self.arrays),
        ]
        # Rare and large: served by the executor, not the fast lane.
        subscription(self, JointTrajectory, 'joint_trajectory', self._on_joint_trajectory, 10)
        self.create_service(SetBool, '~/enable', self._on_enable)
        self.create_timer(cfg.diagnostics_period, self._publish_diagnostics)
        if self.arrays:
            self.get_logger().info(
                f'control of {len(self.joints)} joints {", ".join(self.joint_names)} ('
                f'{describe_overrides(given, self.joint_names)}): '
                + '; '.join(f'{j.name}: {j.cfg.algorithm}, {j.controller.describe()}'
                            for j in self.joints))
        else:
            self.get_logger().info(f'{cfg.algorithm} control of joint {cfg.joint_name!r}: '
                                   f'{self.joints[0].controller.describe()}')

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

    def _apply_config(self, config):
        now = self._now()
        for joint, cfg in zip(self.joints, config.joints):
            joint.configure(cfg, now)
        self._states_out.clear()   # the algorithms are in the messages' layout
        self.get_logger().info('parameters changed: ' + '; '.join(
            f'{j.name}: {j.cfg.algorithm}, {j.controller.describe()}' for j in self.joints))

    # -- commands ----------------------------------------------------------------------------

    def _on_joint_command(self, msg):
        now = None
        try:
            stamp_ns = conversions.stamp_to_ns(msg.header.stamp, 'joint_command')
        except BowdenServoError as error:
            stamp_ns, refusal = None, str(error)
        if self.arrays:
            positions, refused = conversions.joint_positions_from_ros(msg, self.joint_names)
            if stamp_ns is None:
                refused += [(name, refusal) for name in positions]
                positions = {}
        else:
            name = self.joint_names[0]
            try:
                positions = {name: conversions.joint_position_from_ros(msg, name)}
                refused = [] if stamp_ns is not None else [(name, refusal)]
            except BowdenServoError as error:
                positions, refused = {}, [(name, str(error))]
            if refused:
                positions = {}
        for name, reason in refused:
            self.joints[self._index[name]].refuse(reason)
        for name, position in positions.items():
            joint = self.joints[self._index[name]]
            now = self._now() if now is None else now
            try:
                joint.command(position, stamp_ns, now)
            except BowdenServoError as error:
                joint.refuse(str(error))
                continue
            self.follower.end(name)   # the latest command wins
            joint.reference_velocity = 0.0

    def _on_joint_trajectory(self, msg):
        now = self._now()
        try:
            names, points, start_ns = conversions.trajectory_from_ros(msg)
            limits = {j.name: (j.cfg.supervisor.position_min_rad,
                               j.cfg.supervisor.position_max_rad) for j in self.joints}
            trajectory = Trajectory(names, points, None if start_ns is None else start_ns * 1e-9,
                                    limits)
            references = {}
            for name in trajectory.joint_names:
                joint = self.joints[self._index[name]]
                reference = joint.supervisor.reference
                if reference is None:
                    # Never commanded: from where it is, brought within its limits (at rest
                    # the servo lies below position_min).
                    low, high = limits[name]
                    reference = min(high, max(low, joint.position))
                references[name] = reference
            begin = self.follower.submit(trajectory, now, references)
        except BowdenServoError as error:
            self.trajectories_refused += 1
            self.get_logger().warn(f'{error}: the whole trajectory is refused '
                                   f'({self.trajectories_refused} so far)')
            return
        for name in trajectory.joint_names:
            self.joints[self._index[name]].schedule.clear()
        self.trajectories += 1
        self.get_logger().info(
            f'trajectory of {len(trajectory.times_s)} points for '
            f'{", ".join(trajectory.joint_names)} from {begin:.3f} s, '
            f'{trajectory.duration_s:.3f} s long')

    def _follow(self, t_s, now, joints):
        """The trajectories' references at ``t_s`` (s) for ``joints``, as fresh commands."""
        samples = self.follower.sample(t_s)
        for joint in joints:
            sample = samples.get(joint.name)
            if sample is None:
                continue
            position, velocity = sample
            try:   # checked again: the limits may have changed since it came
                joint.supervisor.command(position, now)
                joint.reference_velocity = velocity
            except BowdenServoError as error:
                joint.refuse(f'trajectory {error}')
                self.follower.end(joint.name)
                joint.reference_velocity = 0.0
                continue
            if t_s >= self.follower.end_time(joint.name):
                self.follower.end(joint.name)   # reached: the command timeout runs from here
                joint.reference_velocity = 0.0

    # -- feedback ----------------------------------------------------------------------------

    def _on_servo_state(self, msg):
        now = None
        if self.arrays:
            try:
                entries = conversions.servo_states_supply_from_cdr(msg)
            except BowdenServoError as error:
                self.get_logger().warn(f'servo/state refused: {error}',
                                       throttle_duration_sec=1.0)
                return
            for name, voltage, latency in entries:
                i = self._index.get(name)
                if i is not None:
                    now = self._now() if now is None else now
                    self.joints[i].voltage(voltage, latency, now)
        else:
            self.joints[0].voltage(msg.supply_voltage, msg.command_latency, self._now())

    def _on_joint_states_raw(self, data):
        try:
            msg = self._joint_states_in.parse(data)
        except BowdenServoError as error:
            self.get_logger().warn(f'{error}; ignored', throttle_duration_sec=1.0)
            return
        self._on_joint_states(msg)

    def _on_joint_states(self, msg):
        """A joint_states message (a JointState, or the `conversions.JointStateView` of one)."""
        try:
            stamp_ns = conversions.stamp_to_ns(msg.header.stamp, 'joint_states')
            if self.arrays:
                positions, refused = conversions.joint_positions_from_ros(
                    msg, self.joint_names, 'joint_states')
            else:
                name = self.joint_names[0]
                positions = {name: conversions.joint_position_from_ros(msg, name,
                                                                       'joint_states')}
                refused = []
        except BowdenServoError as error:
            positions, refused = {}, [(n, str(error)) for n in (
                self.joint_names if not self.arrays else
                [n for n in msg.name if n in self._index])]
        answered = []   # (index, joint, position)
        index, joints = self._index, self.joints
        for name, position in positions.items():
            i = index[name]
            joint = joints[i]
            try:
                answered.append((i, joint, joint.supervisor.check_feedback(position)))
            except BowdenServoError as error:
                refused.append((name, str(error)))
        for name, reason in refused:
            # Nothing of it is used: without sound feedback the feedback timeout turns it off.
            joint = self.joints[self._index[name]]
            joint.feedback_refused += 1
            self.get_logger().warn(f'{reason}; measurement of {name!r} ignored',
                                   throttle_duration_sec=1.0)
        if not answered:
            return
        self.feedback_ns = stamp_ns
        now = self._now()
        if self.arrays:
            answered.sort(key=itemgetter(0))   # the node's order, whatever the message's
        if self.follower.joints():
            self._follow(stamp_ns * 1e-9, now, [joint for _, joint, _ in answered])
        for _, joint, position in answered:
            joint.feedback(position, stamp_ns, now)
            joint.control(now, position, stamp_ns)
        self._publish([joint for _, joint, _ in answered], stamp_ns)

    # -- output ------------------------------------------------------------------------------

    def _publish(self, joints, source_ns):
        """The heater command and the controller state of ``joints`` after their step.

        The stamp is taken as the heater command goes out; the state follows it (nothing
        waits on that)."""
        if not self.arrays:
            joint = joints[0]
            stamp_ns = self._now_ns()
            self.heater_pub.publish(conversions.heater_command_to_ros(stamp_ns, joint.duty,
                                                                      source_ns))
            self.state_pub.publish(conversions.controller_state_to_ros(
                joint.name, joint.cfg.algorithm, stamp_ns, joint.mode.value, joint.position,
                joint.out, joint.reference))
            return
        key = tuple(self._index[j.name] for j in joints)
        outs = self._states_out.get(key)
        if outs is None:   # once per set of joints answered (probing the layouts takes ms)
            names = [j.name for j in joints]
            outs = self._states_out[key] = (conversions.HeaterCommandsOut(names),
                                            conversions.ControllerStatesOut(
                                                names, [j.cfg.algorithm for j in joints]))
        heaters, out = outs
        stamp_ns = self._now_ns()
        self.heater_pub.publish(heaters.serialised(stamp_ns, [j.duty for j in joints],
                                                   source_ns))
        stamp = conversions.time_from_ns(stamp_ns)
        nan = math.nan
        for i, joint in enumerate(joints):
            o = joint.out
            if o is None:
                out.fill(i, stamp, joint.mode.value, joint.reference, joint.position, nan, nan,
                         nan, nan, 0.0, False, joint.reference_velocity)
            else:
                out.fill(i, stamp, joint.mode.value, o.reference, joint.position, o.error,
                         o.error_rate, o.error_acceleration, o.sliding_variable, o.duty,
                         o.saturated, joint.reference_velocity)
        self.state_pub.publish(out.publishable(stamp))

    def watchdog(self):
        """Turn the heater off where joint_states have stopped (no message drives a step)."""
        now = self._now()
        faulted = [j for j in self.joints
                   if math.isfinite(j.position) and j.supervisor.step(now).mode == Mode.FAULT]
        if faulted:
            for joint in faulted:
                joint.control(now, joint.position, 0)
            self._publish(faulted, 0)

    def _on_enable(self, request, response):
        now = self._now()
        for joint in self.joints:
            if request.data:
                joint.supervisor.enable(now)
            else:
                joint.supervisor.disable(now)
                joint.schedule.clear()
        if not request.data:
            self.follower.clear()
            for joint in self.joints:
                joint.reference_velocity = 0.0
        response.success = True
        response.message = 'enabled' if request.data else 'disabled: heater off'
        self.get_logger().info(response.message)
        if not request.data:
            off = [j for j in self.joints if math.isfinite(j.position)]
            for joint in off:
                joint.control(now, joint.position, 0)
            if off:
                self._publish(off, 0)
        return response

    def _publish_diagnostics(self):
        node_name = self.get_fully_qualified_name()
        following = self.follower.joints()
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [joint.status(node_name, {
            'following a trajectory': joint.name in following,
            'trajectories accepted': self.trajectories,
            'trajectories refused': self.trajectories_refused}) for joint in self.joints]
        self.diagnostics_pub.publish(array)


def heater_off(node):
    """The safe state on the way out: one last heater command of duty 0, acknowledged."""
    if rclpy.ok():
        stamp_ns = node.get_clock().now().nanoseconds
        if node.arrays:
            node.heater_pub.publish(conversions.heater_commands_to_ros(
                node.joint_names, stamp_ns, [0.0] * len(node.joint_names)))
        else:
            node.heater_pub.publish(conversions.heater_command_to_ros(stamp_ns, 0.0))
        # Destroying the publisher at once could drop it; the hardware interface's own command
        # timeout is the backstop if no subscriber acknowledges.
        node.heater_pub.wait_for_all_acked(Duration(seconds=HEATER_OFF_ACK_TIMEOUT))


def main(args=None):
    run_node('controller', ControllerNode,
             lambda node: spin_ticked(node, node.WATCHDOG_PERIOD, node.watchdog,
                                      node.fast_subscriptions), heater_off, args=args)


if __name__ == '__main__':
    main()
