"""The `estimator` node: the servo's hidden state (wire and tube temperature, xi) online.

Subscribes ``joint_states`` (the measured angle of ``joint_name``) and ``servo/state`` (the
applied duty and the measured supply); publishes ``servo/estimate`` (ServoEstimate) once per
joint_states, stamped as it, and ``/diagnostics`` once per ``diagnostics_period``. The filter
is core.model.estimator's EKF on the design model ``model.*`` (the controller's, the same
default); it runs on the simulator and on the hardware interface alike, as both publish these
two topics. The duty of an estimate's interval is the last servo/state's ``duty_applied``
before the joint_states (the heater ran at it since the previous sample).
"""

from dataclasses import dataclass
import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import ServoEstimate, ServoState

from bowden_servo_ros.core.errors import BowdenServoError, ParameterError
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
        self.duty = 0.0            # the last servo/state's duty_applied
        self.last = None           # the last Estimate
        self.published = 0
        self.refused = 0
        self.restarts = 0
        self.estimate_pub = publisher(self, ServoEstimate, 'servo/estimate', 10)
        self.diagnostics_pub = publisher(self, DiagnosticArray, '/diagnostics', 10)
        self.fast_subscriptions = [
            subscription(self, JointState, 'joint_states', self._on_joint_states,
                         qos_profile_sensor_data),
            subscription(self, ServoState, 'servo/state', self._on_servo_state, 10),
        ]
        self.create_timer(cfg.diagnostics_period, self._publish_diagnostics)
        self.get_logger().info(f'estimating the state of joint {cfg.joint_name!r} '
                               f'(EKF, two nodes: G_wt {cfg.estimator.wire_tube_conductance} '
                               'W/K)')

    def _apply_config(self, cfg):
        self.estimator = StateEstimator(cfg.estimator)   # starts again from the next angle
        self.restarts += 1
        self.get_logger().info('parameters changed: the estimate starts again')

    def _on_servo_state(self, msg):
        voltage = msg.supply_voltage
        duty = msg.duty_applied
        if not (math.isfinite(voltage) and 0.0 <= voltage <= MAX_SUPPLY_VOLTAGE
                and math.isfinite(duty)):
            self.refused += 1
            self.get_logger().warn(f'servo/state refused: supply_voltage {voltage} V, '
                                   f'duty_applied {duty}; keeping the previous values',
                                   throttle_duration_sec=1.0)
            return
        self.supply_voltage = voltage
        self.duty = duty

    def _on_joint_states(self, msg):
        cfg = self.parameters.config
        try:
            angle = conversions.joint_position_from_ros(msg, cfg.joint_name, 'joint_states')
            stamp_ns = conversions.stamp_to_ns(msg.header.stamp, 'joint_states')
            e = self.estimator.update(stamp_ns * 1e-9, angle, self.duty, self.supply_voltage)
        except BowdenServoError as error:
            self.refused += 1
            self.get_logger().warn(f'{error}; measurement ignored', throttle_duration_sec=1.0)
            return
        self.last = e
        self.estimate_pub.publish(conversions.servo_estimate_to_ros(cfg.joint_name,
                                                                    msg.header.stamp, e))
        self.published += 1

    def _publish_diagnostics(self):
        cfg = self.parameters.config
        e = self.last
        level = DiagnosticStatus.OK
        message = 'estimating' if e is not None else 'waiting for joint_states'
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
                'supply voltage (V)': self.supply_voltage,
            })]
        self.diagnostics_pub.publish(array)


def main(args=None):
    run_node('estimator', EstimatorNode,
             lambda node: spin_ticked(node, 0.1, lambda: None, node.fast_subscriptions),
             args=args)


if __name__ == '__main__':
    main()
