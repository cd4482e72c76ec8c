"""The `simulator` node: the simulated servo, a drop-in for the hardware interface.

Subscribes ``servo/heater_command``; publishes ``joint_states``, ``servo/state``,
``simulator/truth`` (temperature, phase fraction) and ``/diagnostics``; with ``time_scale``
other than 1 or ``publish_clock`` it also publishes ``/clock`` so that the other nodes can run
on sim time, and with ``lockstep`` it steps only once the controller has answered the last
joint_states (core.control.lockstep): a run that its replay reproduces exactly, on any machine.

With ``joints`` (a list of names) one node simulates one servo per joint: each its own truth
plant, potentiometer (noise seed), heater guard and parameters (``<joint>.<parameter>``
overrides of the per-joint ones, ros/joints.py). One tick steps every plant and publishes one
``joint_states`` with every joint, ``servo/state`` as ServoStateArray and ``simulator/truth``
as PlantTruthArray, and ``servo/heater_command`` is a HeaterCommandArray: the same topics,
array types. The plants are stepped one by one (TruthPlant), not as a TruthBatch: measured
cheaper below ~40 plants (bench_simulator_node.py --breakdown), and a servo set has fewer.
"""

from dataclasses import dataclass, replace
import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import HeaterCommand, HeaterCommandArray, PlantTruth, \
    PlantTruthArray, ServoState, ServoStateArray

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.control.lockstep import Lockstep
from bowden_servo_ros.core.model.plant import (Potentiometer, PotentiometerParameters,
                                               wire_resistance)
from bowden_servo_ros.core.model.truth import TruthParameters, TruthPlant
from bowden_servo_ros.core.control.safety import HeaterGuard, HeaterSafetyConfig
from bowden_servo_ros.ros import conversions
from bowden_servo_ros.ros.node_main import run_node
from bowden_servo_ros.ros.endpoints import JOINT_STATES_QOS, publisher, subscription
from bowden_servo_ros.ros.spinning import spin_ticked, TickStatistics
from bowden_servo_ros.ros.joints import describe_overrides, joint_list, JointSet, \
    joints_spec, per_joint_specs
from bowden_servo_ros.ros.parameters import parameter_overrides, ParameterSpec, ParameterTable, \
    grouped, joint_name_spec
from bowden_servo_ros.ros.plant_parameters import potentiometer_specs, truth_specs

# These can change while running: disturbance experiments. Their physical ranges (and every
# other plant parameter's) are in the descriptors and the core's validation (PLANT_BOUNDS).
PLANT_LIVE = ('ambient_temperature', 'supply_voltage', 'load_torque')
INITIAL_TEMPERATURE_RANGE = (-40.0, 200.0)   # degC

SPECS = [
    joint_name_spec(),
    joints_spec('simulated servo'),
    ParameterSpec('feedback_rate', 200.0, 'Rate of joint_states and servo/state', 'Hz',
                  1.0, 1000.0, read_only=True),
    ParameterSpec('physics_rate', 1000.0, 'Integration rate of the plant model', 'Hz',
                  100.0, 20000.0, read_only=True),
    ParameterSpec('time_scale', 1.0, 'Sim seconds per wall second; 1 = real time', '1',
                  0.01, 100.0, read_only=True),
    ParameterSpec('publish_clock', False, 'Publish /clock from the simulation (implied when '
                  'time_scale is not 1)', read_only=True),
    ParameterSpec('lockstep', False, 'Step only once the heater command answering the last '
                  'joint_states has come (needs publish_clock or a time_scale other than 1; '
                  'time_scale is then the top speed)', read_only=True),
    ParameterSpec('lockstep_timeout', 0.5, 'Wall time without that answer after which the '
                  'simulation runs free again', 's', 0.001, 60.0, read_only=True),
    ParameterSpec('publish_truth', True, 'Publish simulator/truth', read_only=True),
    ParameterSpec('initial_temperature', math.nan, 'Start temperature; NaN = ambient, fully '
                  'martensite', 'degC', read_only=True),
    ParameterSpec('seed', 0, 'Seed of the potentiometer noise', '', 0, 2 ** 31 - 1,
                  read_only=True),
    # At most the firmware's compiled watchdog ceiling (firmware/PROTOCOL.md), which it mirrors.
    ParameterSpec('safety.command_timeout', 0.1, 'Heater command age that turns the heater '
                  'off', 's', 0.001, 0.25),
    ParameterSpec('safety.duty_max', 1.0, 'Cap on the applied duty', '1', 0.0, 1.0),
    ParameterSpec('safety.temperature_limit', 130.0, 'Wire temperature that cuts the heater',
                  'degC', 0.0, 200.0),
    ParameterSpec('safety.temperature_hysteresis', 10.0, 'Cooling needed before heating again '
                  'after an over-temperature', 'K', 0.0, 50.0),
    ParameterSpec('diagnostics_period', 1.0, 'Period of /diagnostics', 's', 0.1, 60.0,
                  read_only=True),
] + truth_specs('plant', live=PLANT_LIVE) + potentiometer_specs('potentiometer')

# What each joint may set for itself (<joint>.<name>); the rest is node-wide.
PER_JOINT = frozenset(s.name for s in SPECS if s.name.split('.', 1)[0] in (
    'plant', 'potentiometer', 'safety', 'initial_temperature', 'seed'))
# Declared for every joint, so each can be changed at run time; the shared ones are then only
# their start value (read-only).
JOINT_LIVE = tuple(f'plant.{name}' for name in PLANT_LIVE)
SEED_MAX = 2 ** 31 - 1


@dataclass(frozen=True)
class SimulatorConfig:
    """The simulator node's parameters, validated."""

    joint_name: str
    feedback_rate: float
    physics_rate: float
    time_scale: float
    publish_clock: bool
    lockstep: bool
    lockstep_timeout: float
    publish_truth: bool
    initial_temperature: float
    seed: int
    diagnostics_period: float
    safety: HeaterSafetyConfig
    plant: TruthParameters
    potentiometer: PotentiometerParameters

    @staticmethod
    def owns_clock(publish_clock, time_scale):
        """Whether the simulator runs sim time and publishes /clock."""
        return publish_clock or time_scale != 1.0

    @property
    def clock_owner(self):
        return self.owns_clock(self.publish_clock, self.time_scale)

    @classmethod
    def from_values(cls, values):
        plain = {k: v for k, v in values.items() if '.' not in k and k != 'joints'}
        if not plain['joint_name']:
            raise ParameterError('joint_name', plain['joint_name'], 'must not be empty')
        steps = plain['physics_rate'] / plain['feedback_rate']
        if abs(steps - round(steps)) > 1e-9 or steps < 1:
            raise ParameterError('physics_rate', plain['physics_rate'],
                                 'must be a whole multiple of feedback_rate')
        if plain['lockstep'] and not cls.owns_clock(plain['publish_clock'], plain['time_scale']):
            raise ParameterError('lockstep', True, 'needs sim time: set publish_clock, or a '
                                 'time_scale other than 1')
        start = plain['initial_temperature']
        if not (math.isnan(start) or INITIAL_TEMPERATURE_RANGE[0] <= start
                <= INITIAL_TEMPERATURE_RANGE[1]):
            raise ParameterError('initial_temperature', start, 'must be NaN (ambient) or in '
                                 '[{:g}, {:g}] degC: from the coldest ambient to the top of '
                                 'safety.temperature_limit'.format(*INITIAL_TEMPERATURE_RANGE))
        return cls(safety=HeaterSafetyConfig(**grouped(values, 'safety')),
                   plant=TruthParameters(**grouped(values, 'plant')),
                   potentiometer=PotentiometerParameters(**grouped(values, 'potentiometer')),
                   **plain)


class SimulatorSetConfig(JointSet):
    """The configs of the joints one node simulates (`JointSet`)."""

    @classmethod
    def from_values(cls, values):
        def seeded(own, joint, index):
            if f'{joint}.seed' in values:
                return own
            return {**own, 'seed': (own['seed'] + index) % (SEED_MAX + 1)}   # its own noise
        return cls.of(values, SimulatorConfig.from_values, SPECS, PER_JOINT, seeded)


def node_specs(overrides):
    """SPECS with the per-joint ones of ``joints`` given in ``overrides`` (files, -p)."""
    joints = joint_list(overrides.get('joints'), SPECS)
    if not joints:
        return list(SPECS)
    shared = {s.name: s for s in SPECS}
    given = {k: v for k, v in overrides.items() if k.partition('.')[2] not in JOINT_LIVE}
    out = [replace(s, read_only=True) if s.name in JOINT_LIVE else s for s in SPECS]
    out += per_joint_specs(SPECS, joints, given, PER_JOINT)
    for joint in joints:
        for name in JOINT_LIVE:
            start = overrides.get(name, shared[name].default)
            out += [replace(spec, default=shared[name].coerce(start))
                    for spec in per_joint_specs(SPECS, joints, {f'{joint}.{name}': start},
                                                PER_JOINT)]
    return out


class _Joint:
    """One simulated servo of the node: its plant, potentiometer, guard and counters."""

    def __init__(self, cfg):
        self.name = cfg.joint_name
        initial = None if math.isnan(cfg.initial_temperature) else cfg.initial_temperature
        self.plant = TruthPlant(cfg.plant, temperature=initial)
        self.potentiometer = Potentiometer(cfg.potentiometer, seed=cfg.seed)
        self.guard = HeaterGuard(cfg.safety)
        self.cfg = cfg
        self.applied_duty = 0.0
        self.commands_received = 0
        self.commands_refused = 0
        self.command_latency = math.nan      # s, of the command in effect (ServoState)
        self.tick_latency = math.nan         # s, largest of the commands of this tick

    def configure(self, cfg):
        self.cfg = cfg
        self.guard.config = cfg.safety
        self.plant.set_parameters(cfg.plant)

    def command(self, duty, refused, source_ns, published_ns):
        self.commands_refused += refused
        self.commands_received += 1
        self.guard.command(duty, self.plant.state.time)
        if source_ns and published_ns is not None:
            latency = max(0.0, (published_ns - source_ns) * 1e-9)
            self.tick_latency = latency if math.isnan(self.tick_latency) else \
                max(self.tick_latency, latency)

    def step(self, steps, dt):
        plant, guard = self.plant, self.guard
        state = plant.state
        for _ in range(steps):
            self.applied_duty = guard.applied_duty(state.time, state.temperature)
            plant.step(self.applied_duty, dt)
        if not math.isnan(self.tick_latency):
            self.command_latency, self.tick_latency = self.tick_latency, math.nan


class SimulatorNode(Node):
    """Simulated Bowden-tube SMA servos (one, or one per joint) on the hardware interface's
    topics."""

    def __init__(self):
        super().__init__('simulator')
        given = parameter_overrides(self)
        specs = node_specs(given)
        self.parameters = ParameterTable(self, specs, SimulatorSetConfig.from_values,
                                         self._apply_config)
        config = self.parameters.config
        cfg = config.node
        self.arrays = config.arrays
        self.joints = [_Joint(c) for c in config.joints]
        self.joint_names = [j.name for j in self.joints]
        self._index = {name: i for i, name in enumerate(self.joint_names)}
        self.steps_per_tick = int(round(cfg.physics_rate / cfg.feedback_rate))
        self.physics_dt = 1.0 / cfg.physics_rate
        self.clock_owner = cfg.clock_owner
        self.sim_time_ns = self.get_clock().now().nanoseconds if not self.clock_owner else 0
        self.lockstep = Lockstep(cfg.lockstep_timeout) if cfg.lockstep else None
        # A command takes effect from the start of the next tick, the last stamp published.
        self.published_ns = None

        self.joint_pub = publisher(self, JointState, 'joint_states', JOINT_STATES_QOS)
        self.state_pub = publisher(self, ServoStateArray if self.arrays else ServoState,
                                   'servo/state', 10)
        self.truth_pub = (publisher(self, PlantTruthArray if self.arrays else PlantTruth,
                                    'simulator/truth', 10) if cfg.publish_truth else None)
        self.diagnostics_pub = publisher(self, DiagnosticArray, '/diagnostics', 10)
        self.clock_pub = publisher(self, ClockMsg, '/clock', 10) if self.clock_owner else None
        if self.arrays:
            self.heater_sub = subscription(self, HeaterCommandArray, 'servo/heater_command',
                                           self._on_heater_commands, 10)
            self._joint_states = conversions.JointStatesOut(self.joint_names)
            self._servo_states = conversions.ServoStatesOut(
                self.joint_names, [j.cfg.potentiometer.full_scale for j in self.joints])
            self._truths = conversions.PlantTruthsOut(self.joint_names)
        else:
            self.heater_sub = subscription(self, HeaterCommand, 'servo/heater_command',
                                           self._on_heater_command, 10)
        # main() calls tick() at this period of the monotonic clock (spin_ticked), so the
        # simulation also runs when the node is on use_sim_time.
        self.tick_period = 1.0 / cfg.feedback_rate / cfg.time_scale
        self.tick_statistics = TickStatistics()
        self.create_timer(cfg.diagnostics_period / cfg.time_scale, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        own = [j for j in self.joint_names if any(k.startswith(j + '.') for k in given)]
        what = (f'{len(self.joints)} joints {", ".join(self.joint_names)} (own values: '
                f'{describe_overrides(given, own) if own else "none"})'
                if self.arrays else f'joint {cfg.joint_name!r}')
        self.get_logger().info(
            f'simulating {what} ({"tube" if cfg.plant.has_tube else "bare"}'
            f' wire, {cfg.plant.supply_voltage} V) at {cfg.feedback_rate} Hz, '
            f'time scale {cfg.time_scale}{", publishing /clock" if self.clock_owner else ""}'
            f'{", in lockstep with its controller" if self.lockstep else ""}')

    def _apply_config(self, config):
        for joint, cfg in zip(self.joints, config.joints):
            joint.configure(cfg)

    def _on_heater_command(self, msg):
        duty, refused = conversions.heater_duty_or_off(msg, self.get_logger())
        source_ns = conversions.time_to_ns(msg.source_stamp)
        self.joints[0].command(duty, refused, source_ns, self.published_ns)
        if self.lockstep is not None:
            self.lockstep.answered(source_ns)

    def _on_heater_commands(self, msg):
        duties, refused = conversions.heater_duties_from_ros(msg, self.joint_names)
        if not duties:
            return   # another node's joints only
        for name, reason in refused:
            self.get_logger().warn(f'{reason}; heater of {name!r} off',
                                   throttle_duration_sec=1.0)
        refused_names = {name for name, _ in refused}
        source_ns = conversions.time_to_ns(msg.source_stamp)
        for name, duty in duties.items():
            self.joints[self._index[name]].command(duty, name in refused_names, source_ns,
                                                   self.published_ns)
        if self.lockstep is not None:
            self.lockstep.answered(source_ns)

    def _lockstep_may_step(self):
        # The first step waits for a controller to be there, or sim time would run ahead of
        # everyone still starting up; later, Lockstep's timeout covers a controller gone.
        if self.lockstep.published_at is None and not (
                self.joint_pub.get_subscription_count()
                and self.heater_sub.get_publisher_count()):
            return False
        return self.lockstep.may_step(time.monotonic())

    def tick(self):
        """Advance every plant by one feedback period and publish what they show."""
        if self.lockstep is not None and not self._lockstep_may_step():
            return
        cfg = self.parameters.config.node
        steps, dt = self.steps_per_tick, self.physics_dt
        for joint in self.joints:
            joint.step(steps, dt)
        if self.clock_owner:
            self.sim_time_ns += int(round(1e9 / cfg.feedback_rate))
            self.clock_pub.publish(ClockMsg(clock=conversions.time_from_ns(self.sim_time_ns)))
            stamp_ns = self.sim_time_ns
        else:
            stamp_ns = self.get_clock().now().nanoseconds
        if self.arrays:
            self._publish_joints(stamp_ns)
        else:
            self._publish_joint(stamp_ns)

    def _published(self, stamp_ns):
        if self.lockstep is not None:
            self.lockstep.published(stamp_ns, time.monotonic())
        self.published_ns = stamp_ns

    def _publish_joint(self, stamp_ns):
        joint = self.joints[0]
        cfg, plant, guard = joint.cfg, joint.plant, joint.guard
        counts = joint.potentiometer.read(plant.angle)
        pot = cfg.potentiometer
        measured = pot.angle_of(counts)
        self.joint_pub.publish(conversions.joint_state_to_ros(
            cfg.joint_name, stamp_ns, measured, plant.angular_velocity))
        self._published(stamp_ns)
        stamp = conversions.time_from_ns(stamp_ns)
        state = ServoState(joint_name=cfg.joint_name, potentiometer_counts=counts,
                           potentiometer_full_scale=pot.full_scale, position=measured,
                           duty_applied=joint.applied_duty,
                           duty_commanded=guard.commanded_duty,
                           supply_voltage=cfg.plant.supply_voltage, heater_enabled=True,
                           fault_flags=guard.fault_flags,
                           command_latency=joint.command_latency)
        state.header.stamp = stamp
        self.state_pub.publish(state)
        if self.truth_pub is not None:
            s = plant.state
            truth = PlantTruth(joint_name=cfg.joint_name, wire_temperature=s.temperature,
                               martensite_fraction=s.martensite_fraction, branch=s.branch,
                               position=plant.angle, velocity=plant.angular_velocity,
                               heating_power=s.heating_power,
                               wire_resistance=wire_resistance(plant.constants,
                                                               s.martensite_fraction),
                               load_torque=cfg.plant.load_torque,
                               tube_temperature=s.extra.get('tube_temperature', math.nan),
                               wire_stress=s.extra.get('wire_stress', math.nan))
            truth.header.stamp = stamp
            self.truth_pub.publish(truth)

    def _publish_joints(self, stamp_ns):
        # joint_states first, right after the measurement it carries: the controller answers
        # it, so servo/state and simulator/truth (which nothing waits on) are built after.
        stamp = conversions.time_from_ns(stamp_ns)
        counts, positions, velocities = [], [], []
        for joint in self.joints:
            count = joint.potentiometer.read(joint.plant.angle)
            counts.append(count)
            positions.append(joint.cfg.potentiometer.angle_of(count))
            velocities.append(joint.plant.angular_velocity)
        self.joint_pub.publish(self._joint_states.serialised(stamp, positions, velocities))
        self._published(stamp_ns)
        states = self._servo_states
        for i, joint in enumerate(self.joints):
            cfg, guard = joint.cfg, joint.guard
            states.fill(i, stamp, counts[i], positions[i], joint.applied_duty,
                        guard.commanded_duty, cfg.plant.supply_voltage, guard.fault_flags,
                        joint.command_latency)
        self.state_pub.publish(states.publishable(stamp))
        if self.truth_pub is not None:
            truths = self._truths
            for i, joint in enumerate(self.joints):
                plant = joint.plant
                s = plant.state
                truths.fill(i, stamp, s.temperature, s.extra.get('tube_temperature', math.nan),
                            s.extra.get('wire_stress', math.nan), s.martensite_fraction,
                            s.branch, plant.angle, plant.angular_velocity, s.heating_power,
                            wire_resistance(plant.constants, s.martensite_fraction),
                            joint.cfg.plant.load_torque)
            self.truth_pub.publish(truths.publishable(stamp))

    def _publish_diagnostics(self):
        array = DiagnosticArray()
        array.header.stamp = conversions.time_from_ns(self.sim_time_ns) if self.clock_owner \
            else self.get_clock().now().to_msg()
        name = f'{self.get_fully_qualified_name()}: simulated servo'
        array.status = [self._joint_status(joint, f'{name} {joint.name}' if self.arrays
                                           else name) for joint in self.joints]
        self.diagnostics_pub.publish(array)

    def _joint_status(self, joint, name):
        s = joint.plant.state
        guard = joint.guard
        flags = guard.fault_flags
        level = DiagnosticStatus.WARN if flags & ~1 else DiagnosticStatus.OK
        message = 'over temperature: heater cut' if guard.over_temperature else (
            'no fresh heater command: heater off' if flags & 1 else 'ok')
        return conversions.diagnostic_status(name, joint.name, level, message, {
            'wire temperature (degC)': s.temperature,
            'martensite fraction': s.martensite_fraction,
            'duty applied': joint.applied_duty,
            'duty commanded': guard.commanded_duty,
            'fault flags': flags,
            'heater commands received': joint.commands_received,
            'heater commands refused': joint.commands_refused,
            'sim time (s)': s.time,
            **({'lockstep timeouts': self.lockstep.timeouts} if self.lockstep else {}),
        })


def main(args=None):
    run_node('simulator', SimulatorNode,
             lambda node: spin_ticked(node, node.tick_period, node.tick, [node.heater_sub],
                                      statistics=node.tick_statistics), args=args)


if __name__ == '__main__':
    main()
