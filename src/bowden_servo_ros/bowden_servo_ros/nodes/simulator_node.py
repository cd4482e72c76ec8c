"""The `simulator` node: the simulated servo, a drop-in for the hardware interface.

Subscribes ``servo/heater_command``; publishes ``joint_states``, ``servo/state``,
``simulator/truth`` (temperature, phase fraction) and ``/diagnostics``; with ``time_scale``
other than 1 or ``publish_clock`` it also publishes ``/clock`` so that the other nodes can run
on sim time, and with ``lockstep`` it steps only once the controller has answered the last
joint_states (core.control.lockstep): a run that its replay reproduces exactly, on any machine.
"""

from dataclasses import dataclass
import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import HeaterCommand, PlantTruth, ServoState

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
from bowden_servo_ros.ros.parameters import ParameterSpec, ParameterTable, grouped, \
    joint_name_spec
from bowden_servo_ros.ros.plant_parameters import potentiometer_specs, truth_specs

# These can change while running: disturbance experiments. Their physical ranges (and every
# other plant parameter's) are in the descriptors and the core's validation (PLANT_BOUNDS).
PLANT_LIVE = ('ambient_temperature', 'supply_voltage', 'load_torque')
INITIAL_TEMPERATURE_RANGE = (-40.0, 200.0)   # degC

SPECS = [
    joint_name_spec(),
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
        plain = {k: v for k, v in values.items() if '.' not in k}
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


class SimulatorNode(Node):
    """A simulated Bowden-tube SMA servo on the topics of the hardware interface."""

    def __init__(self):
        super().__init__('simulator')
        self.parameters = ParameterTable(self, SPECS, SimulatorConfig.from_values,
                                         self._apply_config)
        cfg = self.parameters.config
        initial = None if math.isnan(cfg.initial_temperature) else cfg.initial_temperature
        self.plant = TruthPlant(cfg.plant, temperature=initial)
        self.potentiometer = Potentiometer(cfg.potentiometer, seed=cfg.seed)
        self.guard = HeaterGuard(cfg.safety)
        self.steps_per_tick = int(round(cfg.physics_rate / cfg.feedback_rate))
        self.physics_dt = 1.0 / cfg.physics_rate
        self.clock_owner = cfg.clock_owner
        self.sim_time_ns = self.get_clock().now().nanoseconds if not self.clock_owner else 0
        self.lockstep = Lockstep(cfg.lockstep_timeout) if cfg.lockstep else None
        self.applied_duty = 0.0
        self.commands_received = 0
        # A command takes effect from the start of the next tick, the last stamp published.
        self.published_ns = None
        self.command_latency = math.nan      # s, of the command in effect (ServoState)
        self.tick_latency = math.nan         # s, largest of the commands of this tick
        self.commands_refused = 0

        self.joint_pub = publisher(self, JointState, 'joint_states', JOINT_STATES_QOS)
        self.state_pub = publisher(self, ServoState, 'servo/state', 10)
        self.truth_pub = (publisher(self, PlantTruth, 'simulator/truth', 10)
                          if cfg.publish_truth else None)
        self.diagnostics_pub = publisher(self, DiagnosticArray, '/diagnostics', 10)
        self.clock_pub = publisher(self, ClockMsg, '/clock', 10) if self.clock_owner else None
        self.heater_sub = subscription(self, HeaterCommand, 'servo/heater_command',
                                       self._on_heater_command, 10)
        # main() calls tick() at this period of the monotonic clock (spin_ticked), so the
        # simulation also runs when the node is on use_sim_time.
        self.tick_period = 1.0 / cfg.feedback_rate / cfg.time_scale
        self.tick_statistics = TickStatistics()
        self.create_timer(cfg.diagnostics_period / cfg.time_scale, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f'simulating joint {cfg.joint_name!r} ({"tube" if cfg.plant.has_tube else "bare"}'
            f' wire, {cfg.plant.supply_voltage} V) at {cfg.feedback_rate} Hz, '
            f'time scale {cfg.time_scale}{", publishing /clock" if self.clock_owner else ""}'
            f'{", in lockstep with its controller" if self.lockstep else ""}')

    def _apply_config(self, cfg):
        self.guard.config = cfg.safety
        self.plant.set_parameters(cfg.plant)

    def _on_heater_command(self, msg):
        duty, refused = conversions.heater_duty_or_off(msg, self.get_logger())
        self.commands_refused += refused
        self.commands_received += 1
        self.guard.command(duty, self.plant.state.time)
        source_ns = conversions.time_to_ns(msg.source_stamp)
        if source_ns and self.published_ns is not None:
            latency = max(0.0, (self.published_ns - source_ns) * 1e-9)
            self.tick_latency = latency if math.isnan(self.tick_latency) else \
                max(self.tick_latency, latency)
        if self.lockstep is not None:
            self.lockstep.answered(conversions.time_to_ns(msg.source_stamp))

    def _lockstep_may_step(self):
        # The first step waits for a controller to be there, or sim time would run ahead of
        # everyone still starting up; later, Lockstep's timeout covers a controller gone.
        if self.lockstep.published_at is None and not (
                self.joint_pub.get_subscription_count()
                and self.heater_sub.get_publisher_count()):
            return False
        return self.lockstep.may_step(time.monotonic())

    def tick(self):
        """Advance the plant by one feedback period and publish what it shows."""
        if self.lockstep is not None and not self._lockstep_may_step():
            return
        cfg = self.parameters.config
        plant = self.plant
        for _ in range(self.steps_per_tick):
            self.applied_duty = self.guard.applied_duty(plant.state.time, plant.state.temperature)
            plant.step(self.applied_duty, self.physics_dt)
        if self.clock_owner:
            self.sim_time_ns += int(round(1e9 / cfg.feedback_rate))
            self.clock_pub.publish(ClockMsg(clock=conversions.time_from_ns(self.sim_time_ns)))
            stamp_ns = self.sim_time_ns
        else:
            stamp_ns = self.get_clock().now().nanoseconds
        counts = self.potentiometer.read(plant.angle)
        pot = cfg.potentiometer
        measured = pot.angle_of(counts)
        self.joint_pub.publish(conversions.joint_state_to_ros(
            cfg.joint_name, stamp_ns, measured, plant.angular_velocity))
        if self.lockstep is not None:
            self.lockstep.published(stamp_ns, time.monotonic())
        stamp = conversions.time_from_ns(stamp_ns)
        self.published_ns = stamp_ns
        if not math.isnan(self.tick_latency):
            self.command_latency, self.tick_latency = self.tick_latency, math.nan
        state = ServoState(joint_name=cfg.joint_name, potentiometer_counts=counts,
                           potentiometer_full_scale=pot.full_scale, position=measured,
                           duty_applied=self.applied_duty,
                           duty_commanded=self.guard.commanded_duty,
                           supply_voltage=cfg.plant.supply_voltage, heater_enabled=True,
                           fault_flags=self.guard.fault_flags,
                           command_latency=self.command_latency)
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

    def _publish_diagnostics(self):
        cfg = self.parameters.config
        s = self.plant.state
        flags = self.guard.fault_flags
        level = DiagnosticStatus.WARN if flags & ~1 else DiagnosticStatus.OK
        message = 'over temperature: heater cut' if self.guard.over_temperature else (
            'no fresh heater command: heater off' if flags & 1 else 'ok')
        array = DiagnosticArray()
        array.header.stamp = conversions.time_from_ns(self.sim_time_ns) if self.clock_owner \
            else self.get_clock().now().to_msg()
        array.status = [conversions.diagnostic_status(
            f'{self.get_fully_qualified_name()}: simulated servo', cfg.joint_name, level,
            message, {
                'wire temperature (degC)': s.temperature,
                'martensite fraction': s.martensite_fraction,
                'duty applied': self.applied_duty,
                'duty commanded': self.guard.commanded_duty,
                'fault flags': flags,
                'heater commands received': self.commands_received,
                'heater commands refused': self.commands_refused,
                'sim time (s)': s.time,
                **({'lockstep timeouts': self.lockstep.timeouts} if self.lockstep else {}),
            })]
        self.diagnostics_pub.publish(array)


def main(args=None):
    run_node('simulator', SimulatorNode,
             lambda node: spin_ticked(node, node.tick_period, node.tick, [node.heater_sub],
                                      statistics=node.tick_statistics), args=args)


if __name__ == '__main__':
    main()
