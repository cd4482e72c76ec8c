"""The fitted device as a ROS 2 parameter file: ``plant.*`` for the simulator, ``model.*`` for
the controller (and `excite`), keyed ``/**`` so that it applies to any node in any namespace:

    simulator --ros-args --params-file config/simulator.yaml --params-file FILE.yaml
    controller --ros-args --params-file config/controller.yaml --params-file FILE.yaml

A node takes the group it declares and ignores the other. ``model.*`` is
`design_parameters` of the fitted truth: the design model the one rule derives from it.
"""

from dataclasses import fields
import math

import yaml

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.plant import PlantParameters
from bowden_servo_ros.core.model.truth import design_parameters, TruthParameters


def _plain(params, cls):
    return {f.name: getattr(params, f.name) for f in fields(cls)}


def parameter_text(truth, comments=()):
    """The YAML text for ``truth`` (`TruthParameters`), with ``comments`` as a header."""
    if not isinstance(truth, TruthParameters):
        raise ParameterError('truth', type(truth).__name__, 'must be TruthParameters')
    tree = {'/**': {'ros__parameters': {
        'plant': _plain(truth, TruthParameters),
        'model': _plain(design_parameters(truth), PlantParameters)}}}
    header = ''.join(f'# {line}\n' for line in comments)
    return header + yaml.safe_dump(tree, sort_keys=False, default_flow_style=False)


def read_truth(path):
    """`TruthParameters` from the ``plant`` group of a parameter file (any node key)."""
    try:
        with open(path, encoding='utf-8') as f:
            tree = yaml.safe_load(f)
    except (OSError, yaml.YAMLError) as error:
        raise ParameterError('initial', str(path), f'cannot be read: {error}') from None
    groups = [v['ros__parameters'].get('plant') for v in (tree or {}).values()
              if isinstance(v, dict) and isinstance(v.get('ros__parameters'), dict)]
    groups = [g for g in groups if isinstance(g, dict)]
    if not groups:
        raise ParameterError('initial', str(path), 'has no ros__parameters.plant group')
    known = {f.name for f in fields(TruthParameters)}
    unknown = sorted(set(groups[0]) - known)
    if unknown:
        raise ParameterError('initial', str(path), f'plant.{unknown[0]} is not a plant '
                             'parameter')
    values = {k: (float(v) if isinstance(v, int) and not isinstance(v, bool) else v)
              for k, v in groups[0].items()}
    for k, v in values.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise ParameterError(f'plant.{k}', v, 'must be finite')
    return TruthParameters(**values)
