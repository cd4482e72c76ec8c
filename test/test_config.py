"""Each node's config/<node>.yaml holds exactly the parameters it declares, at their defaults."""

import math

import pytest
import yaml

from conftest import TOP
from helpers.parameter_tables import NODES



def flatten(tree, prefix=''):
    out = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def same(a, b):
    if isinstance(a, float) or isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-12)
    return a == b and type(a) is type(b)


@pytest.mark.parametrize('node, module', NODES.items())
def test_yaml_holds_every_declared_parameter_at_its_default(node, module):
    specs = __import__(module, fromlist=['SPECS']).SPECS
    tree = yaml.safe_load((TOP / f'config/{node}.yaml').read_text())
    key = f'/**/{node}'
    assert list(tree) == [key], 'one node per file, keyed by its name in any namespace'
    shipped = flatten(tree[key]['ros__parameters'])
    declared = {s.name: s.default for s in specs}
    assert sorted(shipped) == sorted(declared)
    wrong = {k: (shipped[k], v) for k, v in declared.items() if not same(shipped[k], v)}
    assert not wrong, f'YAML value differs from the declared default: {wrong}'


@pytest.mark.parametrize('module', NODES.values())
def test_every_parameter_has_a_description_and_numbers_a_unit(module):
    for spec in __import__(module, fromlist=['SPECS']).SPECS:
        assert spec.description, spec.name
        if isinstance(spec.default, float):
            assert spec.unit, f'{spec.name} has no unit'
