"""The layout shows the architecture: core/ has a subpackage per domain, imports point core-ward.

core/model (the device model and its analysis) needs only the shared modules at core/'s root;
control/ and link/ build on the model; bags/ stands alone; ident/ (identification of a user's
device: the experiment, the fit from bags) builds on the model and reads bags. Nodes, ROS
adapters and tools sit outside and may import the core, never the other way round.
"""

import ast

from conftest import TOP

PACKAGE = TOP / 'src/bowden_servo_ros/bowden_servo_ros'
SUBPACKAGES = {'model', 'control', 'link', 'bags', 'ident'}
# What each part may import from the package. 'core': the modules at core/'s root.
ALLOWED = {
    'core': {'core'},
    'core.model': {'core', 'core.model'},
    'core.control': {'core', 'core.model', 'core.control'},
    'core.link': {'core', 'core.model', 'core.link'},
    'core.bags': {'core', 'core.bags'},
    'core.ident': {'core', 'core.model', 'core.bags', 'core.ident'},
}


def part_of(module):
    """'core.model' for bowden_servo_ros.core.model.plant, 'nodes' for a node, and so on."""
    parts = module.split('.')[1:]
    if parts[0] == 'core' and len(parts) > 2 and parts[1] in SUBPACKAGES:
        return '.'.join(parts[:2])
    return parts[0]


def imports(path):
    """The package's modules that the file at ``path`` imports."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and (node.module or '').startswith('bowden_servo_ros'):
            # `from bowden_servo_ros.core.model import plant` imports core.model.plant
            found.update(f'{node.module}.{a.name}' for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith('bowden_servo_ros'))
    return found


def modules():
    for path in sorted(PACKAGE.rglob('*.py')):
        name = '.'.join(('bowden_servo_ros',) + path.relative_to(PACKAGE).with_suffix('').parts)
        yield name, path


def test_core_has_a_subpackage_per_domain():
    subpackages = {p.name for p in (PACKAGE / 'core').iterdir() if (p / '__init__.py').exists()}
    assert subpackages == SUBPACKAGES
    flat = sorted(p.stem for p in (PACKAGE / 'core').glob('*.py') if p.stem != '__init__')
    # Only what every part shares stays at core/'s root.
    assert flat == ['contract', 'errors'], flat


def test_imports_point_core_ward():
    wrong = []
    for name, path in modules():
        part = part_of(name)
        for target in imports(path):
            if not target.startswith('bowden_servo_ros.core'):
                if part.startswith('core'):
                    wrong.append(f'{name} imports {target}: the core imports no adapter')
                continue
            if part in ALLOWED and part_of(target) not in ALLOWED[part]:
                wrong.append(f'{name} imports {target}')
    assert not wrong, '\n'.join(wrong)


def test_the_module_graph_has_no_cycles():
    found = dict(modules())

    def module_of(target):   # bowden_servo_ros.core.model.plant.Plant -> ...core.model.plant
        while target not in found and '.' in target:
            target = target.rsplit('.', 1)[0]
        return target

    graph = {name: {module_of(t) for t in imports(path)} - {name}
             for name, path in found.items()}
    # Depth-first search with colours: grey on the stack, black done.
    colour, cycle = {}, []

    def visit(node, stack):
        colour[node] = 'grey'
        for nxt in graph.get(node, ()):
            if colour.get(nxt) == 'grey':
                cycle.append(stack[stack.index(nxt):] + [nxt] if nxt in stack else [node, nxt])
            elif nxt in graph and nxt not in colour:
                visit(nxt, stack + [nxt])
        colour[node] = 'black'

    for node in graph:
        if node not in colour:
            visit(node, [node])
    assert not cycle, cycle
