"""The `estimator` node: the servo's hidden state (wire and tube temperature, xi) online.

Subscribes ``servo/state`` (the measured angle, the applied duty and the measured supply of
``joint_name``, one per feedback sample); publishes ``servo/estimate`` (ServoEstimate) once per
servo/state that has an angle, stamped as it (the stamp of that sample's joint_states), and
``/diagnostics`` once per ``diagnostics_period``. The filter is core.model.estimator's EKF on
the design model ``model.*`` (the controller's, the same default); it runs on the simulator and
on the hardware interface alike, as both publish servo/state. A sample's ``duty_applied`` is
the duty the heater ran at over the interval that ends at it (the simulator's, exactly; the
hardware's duty in effect at the frame, set by the command answering the previous one).

CPU (``bench_estimator.py --node``): at 200 Hz rclpy's per-message machinery costs more than
the filter, so the node takes one topic, not joint_states and servo/state (each subscription
cost ~2 % of a core in the middleware and the wake-ups); takes it raw and reads only the five
fields it uses (a ServoState message object took ~0.1 ms to build); publishes the estimate as
packed bytes (the same for a ServoEstimate object); and takes the samples in batches every
``BATCH_PERIOD`` rather than waking per message (~2 % more), so an estimate is out at most
20 ms after its sample: nothing in the stack acts on it faster (the thermal time constants are
0.2-6 s).
"""

from dataclasses import dataclass
import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from bowden_servo_msgs.msg import ServoEstimate, ServoState

from bowden_servo_ros.core.errors import BowdenServoError, CommandError, ParameterError
from bowden_servo_ros.core.model.estimator import EstimatorConfig, StateEstimator
from bowden_servo_ros.core.model.plant import PlantParameters, PotentiometerParameters
from bowden_servo_ros.ros import conversions
from bowden_servo_ros.ros.node_main import run_node
from bowden_servo_ros.ros.endpoints import publisher, subscription
from bowden_servo_ros.ros.parameters import ParameterSpec, ParameterTable, grouped, \
    joint_name_spec
from bowden_servo_ros.ros.plant_parameters import DESIGN_MODEL, plant_specs, potentiometer_specs
from bowden_servo_ros.ros.spinning import spin_ticked

DEFAULTS = EstimatorConfig(plant=DESIGN_MODEL)
# servo/state's supply above it is not a reading (as the controller's check).
MAX_SUPPLY_VOLTAGE = 60.0
# s: servo/state is taken in batches this often (module docstring), and the executor serves
# the parameter services and the diagnostics timer this often.
BATCH_PERIOD = 0.02
SERVICE_PERIOD = 0.1
# The subscription's queue holds the samples of a batch with room to spare: 100 is 0.5 s at
# 200 Hz, 60 ms at a simulator's 8x time scale.
SERVO_STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)

SPECS = [
    joint_name_spec(),
    ParameterSpec('filter.wire_tube_conductance', DEFAULTS.wire_tube_conductance,
                  'G_wt of the two-node split of model.* (0: one lumped node)', 'W/K', 0.0, 1.0),
    ParameterSpec('filter.power_error', DEFAULTS.power_error, 'Relative 1-sigma error of the '
                  'heating power', '1', 0.0, 1.0),
    ParameterSpec('filter.loss_error', DEFAULTS.loss_error, 'Relative 1-sigma error of the '
                  'loss to ambient', '1', 0.0, 1.0),
    ParameterSpec('filter.ambient_std', DEFAULTS.ambient_std_k, '1-sigma error of the ambient '
                  'temperature', 'K', 0.0, 50.0),
    ParameterSpec('filter.kinetics_error', DEFAULTS.kinetics_error, 'Relative 1-sigma error of '
                  'the predicted xi increment', '1', 0.0, 1.0),
    ParameterSpec('filter.xi_rate_std', DEFAULTS.xi_rate_std, 'xi random walk', '1/sqrt(s)',
                  0.0, 1.0),
    ParameterSpec('filter.mechanics_std', DEFAULTS.mechanics_std_rad, 'Angle error the static '
                  'map angle(xi) leaves out (friction, damping lag)', 'rad', 0.0, 0.2),
    ParameterSpec('filter.hysteresis_std', DEFAULTS.hysteresis_std_k, 'Error of the '
                  'temperature read off the kinetic branch', 'K', 0.01, 50.0),
    ParameterSpec('filter.hysteresis_correlation', DEFAULTS.hysteresis_correlation_s,
                  'Correlation time of the branch error', 's', 0.0, 60.0),
    ParameterSpec('filter.min_branch_slope', DEFAULTS.min_branch_slope, 'The branch tells the '
                  'temperature where |dxi/dT| is at least this', '1/K', 0.0, 1.0),
    ParameterSpec('filter.reversal_band', DEFAULTS.reversal_band_k, 'A reversal of the wire '
                  'temperature counts (re-anchors the branch) past this', 'K', 0.0, 50.0),
    ParameterSpec('filter.heat_bias_std', DEFAULTS.heat_bias_std_w, 'Prior 1-sigma of the '
                  'heat-balance bias state', 'W', 0.0, 50.0),
    ParameterSpec('filter.heat_bias_rate', DEFAULTS.heat_bias_rate_w, 'Drift of the '
                  'heat-balance bias', 'W/sqrt(s)', 0.0, 10.0),
    ParameterSpec('filter.initial_temperature_std', DEFAULTS.initial_temperature_std_k,
                  'Prior 1-sigma of the temperatures at a start (ambient)', 'K', 0.01, 200.0),
    ParameterSpec('filter.max_gap', DEFAULTS.max_gap_s, 'A longer gap between joint_states '
                  'restarts the filter from the angle', 's', 0.001, 60.0),
    ParameterSpec('diagnostics_period', 1.0, 'Period of /diagnostics', 's', 0.1, 60.0,
                  read_only=True),
] + plant_specs('model', defaults=DESIGN_MODEL) + potentiometer_specs('potentiometer')


@dataclass(frozen=True)
class EstimatorNodeConfig:
    """The estimator node's parameters, validated."""

    joint_name: str
    diagnostics_period: float
    estimator: EstimatorConfig

    @classmethod
    def from_values(cls, v):
        if not v['joint_name']:
            raise ParameterError('joint_name', v['joint_name'], 'must not be empty')
        f = grouped(v, 'filter')
        estimator = EstimatorConfig(
            plant=PlantParameters(**grouped(v, 'model')),
            potentiometer=PotentiometerParameters(**grouped(v, 'potentiometer')),
            wire_tube_conductance=f['wire_tube_conductance'], power_error=f['power_error'],
            loss_error=f['loss_error'], ambient_std_k=f['ambient_std'],
            kinetics_error=f['kinetics_error'], xi_rate_std=f['xi_rate_std'],
            mechanics_std_rad=f['mechanics_std'], hysteresis_std_k=f['hysteresis_std'],
            hysteresis_correlation_s=f['hysteresis_correlation'],
            min_branch_slope=f['min_branch_slope'], reversal_band_k=f['reversal_band'],
            heat_bias_std_w=f['heat_bias_std'], heat_bias_rate_w=f['heat_bias_rate'],
            initial_temperature_std_k=f['initial_temperature_std'], max_gap_s=f['max_gap'])
        return cls(joint_name=v['joint_name'], diagnostics_period=v['diagnostics_period'],
                   estimator=estimator)


class EstimatorNode(Node):
    """The state estimate of one servo, on the topics of the contract."""

    def __init__(self):
        super().__init__('estimator')
        self.parameters = ParameterTable(self, SPECS, EstimatorNodeConfig.from_values,
                                         self._apply_config)
        cfg = self.parameters.config
        self.estimator = StateEstimator(cfg.estimator)
        self.supply_voltage = cfg.estimator.plant.supply_voltage   # until servo/state tells
        self.duty = 0.0            # the last good duty_applied
        self.last = None           # the last Estimate
        self.published = 0
        self.refused = 0
        self.without_angle = 0     # samples with no position (the hardware's link lost)
        self.restarts = 0
        self.estimate_out = conversions.ServoEstimateOut(cfg.joint_name)
        # A batch's estimates go out together: room for a late batch, as the subscription has
        self.estimate_pub = publisher(self, ServoEstimate, 'servo/estimate',
                                      SERVO_STATE_QOS.depth)
        self.diagnostics_pub = publisher(self, DiagnosticArray, '/diagnostics', 10)
        self.servo_state_sub = subscription(self, ServoState, 'servo/state',
                                            self._on_servo_state, SERVO_STATE_QOS, raw=True)
        self.create_timer(cfg.diagnostics_period, self._publish_diagnostics)
        self.get_logger().info(f'estimating the state of joint {cfg.joint_name!r} '
                               f'(EKF, two nodes: G_wt {cfg.estimator.wire_tube_conductance} '
                               'W/K)')

    def _apply_config(self, cfg):
        self.estimator = StateEstimator(cfg.estimator)   # starts again from the next angle
        self.estimate_out = conversions.ServoEstimateOut(cfg.joint_name)
        self.restarts += 1
        self.get_logger().info('parameters changed: the estimate starts again')

    def take_samples(self):
        """Estimate every servo/state sample queued since the last call (the spin's tick)."""
        sub = self.servo_state_sub
        handle = sub.handle
        while True:
            with handle:
                taken = handle.take_message(sub.msg_type, True)
            if taken is None:
                return
            self._on_servo_state(taken[0])

    def _on_servo_state(self, data):
        """One serialised ServoState: estimate its sample and publish the estimate."""
        cfg = self.parameters.config
        try:
            stamp_ns, joint, angle, duty, voltage = conversions.servo_state_fields_from_cdr(data)
            if joint != cfg.joint_name:
                raise CommandError('servo/state', f'is for joint {joint!r}, not '
                                   f'{cfg.joint_name!r} (joint_name)')
        except BowdenServoError as error:
            self.refused += 1
            self.get_logger().warn(f'{error}; sample ignored', throttle_duration_sec=1.0)
            return
        if not (math.isfinite(voltage) and 0.0 <= voltage <= MAX_SUPPLY_VOLTAGE
                and math.isfinite(duty)):
            self.refused += 1
            self.get_logger().warn(f'servo/state: supply_voltage {voltage} V, duty_applied '
                                   f'{duty}; estimating with the previous values',
                                   throttle_duration_sec=1.0)
        else:
            self.supply_voltage = voltage
            self.duty = duty
        if not math.isfinite(angle):
            self.without_angle += 1
            return
        e = self.estimator.update(stamp_ns * 1e-9, angle, self.duty, self.supply_voltage)
        self.last = e
        self.estimate_pub.publish(self.estimate_out.serialised(stamp_ns, e))
        self.published += 1

    def _publish_diagnostics(self):
        cfg = self.parameters.config
        e = self.last
        level = DiagnosticStatus.OK
        message = 'estimating' if e is not None else 'waiting for servo/state'
        if e is not None and not all(math.isfinite(x) for x in (
                e.temperature, e.temperature_variance, e.martensite_fraction)):
            level, message = DiagnosticStatus.ERROR, 'estimate not finite'
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [conversions.diagnostic_status(
            f'{self.get_fully_qualified_name()}: state estimate', cfg.joint_name, level,
            message, {
                'wire temperature (degC)': e.temperature if e else math.nan,
                'wire temperature sd (K)': math.sqrt(e.temperature_variance) if e else math.nan,
                'tube temperature (degC)': e.tube_temperature if e else math.nan,
                'martensite fraction': e.martensite_fraction if e else math.nan,
                'branch': e.branch if e else 0,
                'estimates published': self.published,
                'messages refused': self.refused,
                'samples without an angle': self.without_angle,
                'supply voltage (V)': self.supply_voltage,
            })]
        self.diagnostics_pub.publish(array)


def main(args=None):
    run_node('estimator', EstimatorNode,
             lambda node: spin_ticked(node, BATCH_PERIOD, node.take_samples,
                                      service_period=SERVICE_PERIOD),
             args=args)


if __name__ == '__main__':
    main()
