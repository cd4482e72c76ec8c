"""Parameter specs of the plant model and the potentiometer, shared by the nodes that hold them.

The simulator declares them as ``plant.*`` (the device it simulates: the truth plant's
`TruthParameters`), the controller as ``model.*`` (the device its design assumes: the lumped
`PlantParameters`, whose defaults `design_parameters` derives from the truth plant's). Each
numeric one carries its physical range in the descriptor, the core's `PLANT_BOUNDS` (with the
reason for each), so rclpy refuses a value outside it before the node sees it; the core's
validation refuses what depends on other values (the load the wire carries, the tube's bore).
"""

from dataclasses import fields
import math

from bowden_servo_ros.core.model.plant import (PLANT_BOUNDS, PlantParameters,
                                               PotentiometerParameters)
from bowden_servo_ros.core.model.truth import design_parameters, TRUTH_BOUNDS, TruthParameters
from bowden_servo_ros.ros.parameters import ParameterSpec

# The device ``model.*`` assumes by default (the controller's, the estimator's, excite's): the
# design model the one rule derives from the truth plant the simulator runs.
DESIGN_MODEL = design_parameters(TruthParameters())

# Unit and meaning of each plant parameter; the defaults are PlantParameters'.
PLANT_DOCS = {
    'wire_diameter': ('m', 'NiTi wire diameter'),
    'wire_length': ('m', 'Active wire length, inside the tube'),
    'wire_density': ('kg/m^3', 'NiTi density'),
    'wire_specific_heat': ('J/(kg K)', 'NiTi specific heat'),
    'latent_heat': ('J/kg', 'Latent heat of the transformation'),
    'resistivity_martensite': ('ohm m', 'Resistivity, martensite'),
    'resistivity_austenite': ('ohm m', 'Resistivity, austenite'),
    'youngs_modulus_martensite': ('Pa', "Young's modulus, martensite"),
    'youngs_modulus_austenite': ('Pa', "Young's modulus, austenite"),
    'recoverable_strain': ('1', 'Reliable recoverable strain eps_L'),
    'austenite_centre_temperature': ('degC', 'C_A: centre of the M->A transformation'),
    'martensite_centre_temperature': ('degC', 'C_M: centre of the A->M transformation'),
    'transformation_steepness': ('1/K', 'k: steepness of the logistic phase kinetics'),
    'has_tube': ('', 'True: wire in the PTFE Bowden tube; false: bare wire in still air'),
    'tube_outer_diameter': ('m', 'PTFE tube outer diameter'),
    'tube_inner_diameter': ('m', 'PTFE tube inner diameter'),
    'tube_density': ('kg/m^3', 'PTFE density'),
    'tube_specific_heat': ('J/(kg K)', 'PTFE specific heat'),
    'heat_transfer_coefficient': ('W/(m^2 K)', 'h on the tube outer surface'),
    'bare_wire_heat_transfer_coefficient': ('W/(m^2 K)', 'h on the bare wire surface'),
    'ambient_temperature': ('degC', 'Ambient temperature T_inf'),
    'supply_voltage': ('V', 'Heater supply voltage'),
    'effective_mass': ('kg', 'Rocker and horn inertia seen at the wire end'),
    'damping': ('N s/m', 'Viscous damping at the wire end'),
    'antagonist_preload': ('N', 'Antagonist band force at zero contraction'),
    'antagonist_stiffness': ('N/m', 'Antagonist band rate (slightly negative)'),
    'load_torque': ('N m', 'External load torque, positive opposes heating'),
    'angle_at_rest': ('rad', 'Rocker angle at zero contraction'),
    'stroke_angle': ('rad', 'Rocker swing for the full stroke'),
    # The truth plant's own (TruthParameters)
    'wire_tube_conductance': ('W/K', 'Wire-to-tube conductance across the air gap'),
    'stress_coefficient': ('Pa/K', 'Clausius-Clapeyron slope: stress per K of shift of the '
                           'transformation temperatures'),
    'reference_stress': ('Pa', 'Wire stress at which the transformation temperatures hold'),
    'coulomb_friction': ('N', 'Coulomb friction of the rocker, at the wire end'),
}
POTENTIOMETER_DOCS = {
    'resolution_bits': ('bit', 'ADC resolution after oversampling'),
    'electrical_travel': ('rad', 'Potentiometer angle over the full ADC range'),
    'counts_at_zero': ('counts', 'Reading at joint angle 0'),
    'gain_error': ('1', 'Relative error of the counts per rad'),
    'noise_counts': ('counts', 'Standard deviation of the reading noise'),
    'direction': ('', 'Wiring of the track ends: +1 or -1'),
}
# The potentiometer's ranges; the core checks counts_at_zero against the ADC's full scale.
POTENTIOMETER_BOUNDS = {
    'resolution_bits': (4, 24),               # ADCs as built
    'electrical_travel': (0.01, 2 * math.pi),  # rad: at most one turn
    'counts_at_zero': (0.0, float((1 << 24) - 1)),
    'gain_error': (-0.5, 0.5),
    'noise_counts': (0.0, 100.0),
    'direction': (-1, 1),
}


def _group_specs(prefix, dataclass_type, docs, bounds, live, defaults=None):
    defaults = defaults if defaults is not None else dataclass_type()
    return [ParameterSpec(f'{prefix}.{f.name}', getattr(defaults, f.name), docs[f.name][1],
                          unit=docs[f.name][0], minimum=bounds.get(f.name, (None,))[0],
                          maximum=bounds.get(f.name, (None, None))[1],
                          read_only=f.name not in live)
            for f in fields(dataclass_type)]


def plant_specs(prefix, live=(), defaults=None):
    """Specs of every `PlantParameters` field as ``<prefix>.<field>``; ``live`` ones writable.

    ``defaults``: a `PlantParameters` whose values are the defaults (else the dataclass's).
    """
    return _group_specs(prefix, PlantParameters, PLANT_DOCS, PLANT_BOUNDS, live, defaults)


def truth_specs(prefix, live=()):
    """Specs of every `TruthParameters` field as ``<prefix>.<field>``; ``live`` ones writable."""
    return _group_specs(prefix, TruthParameters, PLANT_DOCS, {**PLANT_BOUNDS, **TRUTH_BOUNDS},
                        live)


def potentiometer_specs(prefix):
    """Specs of every `PotentiometerParameters` field as ``<prefix>.<field>``, read-only."""
    return _group_specs(prefix, PotentiometerParameters, POTENTIOMETER_DOCS,
                        POTENTIOMETER_BOUNDS, ())
