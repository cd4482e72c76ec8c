"""Sections 4 and 5 of the fault benchmark: bad parameters, and bad requests on every service.

Every node runs as a process with its shipped YAML (the hardware interface against an
emulator on a pty, once inactive and once active). Section 4 sets, through the node's own
rcl_interfaces/SetParameters service, each declared parameter (`SPECS` of its module) to every
value that is not one: NaN, +-inf, +-1e308, int64 extremes for an integer, a wrong type, a
choice not offered; and for the safety parameters values that switch a protection off. A value
the description gives a meaning (NaN when it says "NaN = ...", a negative number when it says
"< 0 = ...") is not counted as bad. An accepted bad value is listed, then set back.
Section 5 sends bad requests to every service: lifecycle change_state with every transition id
0..255 in every primary state, the other lifecycle services, ~/enable, the bag nodes'
~/pause, ~/resume and ~/split in every order, and the parameter services with unknown names,
wrong types and odd prefixes. A node that ends (or stops answering) is counted and restarted.
"""

import importlib
import math
import pathlib
import tempfile
import time

from faults_common import (
    alive, ClockedEmulator, Row, Rows, start_node, stop_all, wait_until)
import rclpy.parameter

from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetAvailableStates, GetAvailableTransitions, GetState
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import (DescribeParameters, GetParameters, GetParameterTypes,
                                ListParameters, SetParameters, SetParametersAtomically)
from std_srvs.srv import SetBool, Trigger

CALL_S = 3.0      # s a service may take to answer before the node counts as not answering
# Values that switch a protection off, though inside today's declared ranges (issue 10).
LOOSENING = {
    'hardware_interface': {'timeouts.heater_command': [10.0, 1.0],
                           'mcu.watchdog_timeout': [5.0, 1.0], 'mcu.thermal_limit': [200.0, 116.0],
                           'timeouts.feedback_age': [10.0], 'mcu.pot_open_below': [0],
                           'mcu.pot_shorted_above': [4095], 'limits.position_max': [3.2]},
    'simulator': {'safety.command_timeout': [10.0], 'plant.ambient_temperature': [-300.0, 1e6],
                  'plant.supply_voltage': [1e6], 'plant.load_torque': [1e9]},
    'controller': {'feedback_timeout': [10.0], 'limits.position_max': [3.2],
                   'limits.position_min': [-3.2]},
}
MODULES = {'simulator': 'simulator_node', 'controller': 'controller_node',
           'hardware_interface': 'hardware_interface_node', 'bag_recorder': 'bag_recorder_node',
           'bag_player': 'bag_player_node'}


def specs(node):
    return importlib.import_module(f'bowden_servo_ros.nodes.{MODULES[node]}').SPECS


def bad_values(spec):
    """(value, why) pairs that are not values of ``spec``; documented meanings left out."""
    text = spec.description
    d = spec.default
    out = []
    if isinstance(d, bool):
        out += [('bad', 'wrong type'), (1, 'wrong type'), (math.nan, 'wrong type')]
    elif isinstance(d, int):
        out += [(math.nan, 'wrong type'), (1e308, 'wrong type'), ('bad', 'wrong type'),
                (2 ** 63 - 1, 'int64 max'), (-2 ** 63, 'int64 min')]
        if spec.choices:
            out.append((max(spec.choices) + 7, 'not a choice'))
    elif isinstance(d, float):
        out += [(math.inf, '+inf'), (-math.inf, '-inf'), (1e308, '+1e308'),
                (-1e308, '-1e308'), ('bad', 'wrong type'), (True, 'wrong type')]
        if 'NaN' not in text:
            out.append((math.nan, 'NaN'))
        if '< 0' in text:
            out = [(v, w) for v, w in out if not (isinstance(v, float) and v < 0)]
    elif isinstance(d, str):
        out += [(math.nan, 'wrong type'), (42, 'wrong type')]
        if spec.choices:
            out.append(('bogus', 'not a choice'))
    elif isinstance(d, (list, tuple)):
        out += [(math.nan, 'wrong type'), (42, 'wrong type')]
    return out


def to_msg(name, value):
    return rclpy.parameter.Parameter(name, value=value).to_parameter_msg()


class NodeUnderTest:
    """One node process, in a given primary state for the hardware interface."""

    def __init__(self, observer, node, state=None, tmp=None):
        self.observer = observer
        self.node = node
        self.state = state              # 'inactive' / 'active' / None
        self.tmp = pathlib.Path(tmp or tempfile.mkdtemp(prefix='bsv_params_'))
        self.emulator = None
        self.proc = None
        self.ended = 0
        self.dead = False          # it did not come back after ending
        self.start()

    def start(self):
        params, cwd = [], self.tmp
        if self.node == 'hardware_interface':
            if self.emulator is None:
                link = str(self.tmp / 'ttyMCU')
                self.emulator = ClockedEmulator(link_path=link, seed=1, clock_code=False)
                self.emulator.start()
            params = [f'port:={self.tmp / "ttyMCU"}']
        elif self.node == 'bag_recorder':
            params = [f'output:={self.tmp / f"bag{time.monotonic_ns()}"}']
        elif self.node == 'bag_player':
            params = [f'bag:={self.tmp / "played"}', 'loop:=true']
        self.proc = start_node(self.node, params, cwd=cwd)
        ok = wait_until(lambda: self.list_ok(), 30.0, 0.05)
        if ok and self.node == 'hardware_interface':
            self.enter(self.state or 'unconfigured')
        return ok

    def list_ok(self):
        r = self.observer.call(ListParameters, f'{self.node}/list_parameters',
                               ListParameters.Request(), 1.0)
        return r is not None

    def change(self, transition_id):
        r = self.observer.call(ChangeState, f'{self.node}/change_state',
                               ChangeState.Request(transition=Transition(id=transition_id)),
                               CALL_S)
        return None if r is None else r.success

    def get_state(self):
        r = self.observer.call(GetState, f'{self.node}/get_state', GetState.Request(), CALL_S)
        return None if r is None else r.current_state.id

    def enter(self, state):
        """Bring the hardware interface to ``state`` ('unconfigured', 'inactive', 'active')."""
        want = {'unconfigured': State.PRIMARY_STATE_UNCONFIGURED,
                'inactive': State.PRIMARY_STATE_INACTIVE,
                'active': State.PRIMARY_STATE_ACTIVE}[state]
        path = {State.PRIMARY_STATE_UNCONFIGURED: {
                    State.PRIMARY_STATE_INACTIVE: Transition.TRANSITION_CONFIGURE,
                    State.PRIMARY_STATE_ACTIVE: Transition.TRANSITION_CONFIGURE},
                State.PRIMARY_STATE_INACTIVE: {
                    State.PRIMARY_STATE_UNCONFIGURED: Transition.TRANSITION_CLEANUP,
                    State.PRIMARY_STATE_ACTIVE: Transition.TRANSITION_ACTIVATE},
                State.PRIMARY_STATE_ACTIVE: {
                    State.PRIMARY_STATE_UNCONFIGURED: Transition.TRANSITION_DEACTIVATE,
                    State.PRIMARY_STATE_INACTIVE: Transition.TRANSITION_DEACTIVATE}}
        for _ in range(4):
            now = self.get_state()
            if now == want:
                return True
            if now is None or now not in path:
                return False
            self.change(path[now][want])
        return self.get_state() == want

    def ensure(self, answered=True):
        """Restart the node if it ended (or, after no answer, stopped answering); True if so."""
        if alive(self.proc) and (answered or self.list_ok()):
            return False
        self.ended += 1
        stop_all(self.proc)
        self.dead = not self.start()
        return True

    def close(self):
        stop_all(self.proc)
        if self.emulator is not None:
            self.emulator.stop()


def _set_many(nut, pairs):
    """Set each (name, value) of ``pairs`` (one request, judged one by one as rclpy does);
    [True accepted / False refused] per pair, or None without an answer."""
    r = nut.observer.call(SetParameters, f'{nut.node}/set_parameters',
                          SetParameters.Request(parameters=[to_msg(n, v) for n, v in pairs]),
                          CALL_S)
    if r is None or len(r.results) != len(pairs):
        return None
    return [x.successful for x in r.results]


def parameters_row(nut, label):
    """Round k sets every parameter to its k-th bad value in one request: a node answers
    about ten service requests a second, so one request per value would take minutes."""
    tried, accepted, details = 0, [], []
    table = [(spec, bad_values(spec) + [
        (v, 'loosens protection') for v in LOOSENING.get(nut.node, {}).get(spec.name, [])])
        for spec in specs(nut.node)]
    rounds = max(len(v) for _, v in table)
    for k in range(rounds):
        batch = [(spec, *values[k]) for spec, values in table if k < len(values)]
        if nut.dead or not batch:
            break
        tried += len(batch)
        results = _set_many(nut, [(spec.name, value) for spec, value, _ in batch])
        if nut.ensure(answered=results is not None) or results is None:
            details.append(f'round {k}: no answer or node ended '
                           f'({", ".join(f"{s.name}={v!r}" for s, v, _ in batch[:4])} ...)')
            continue
        taken = [(spec, value, why) for (spec, value, why), ok in zip(batch, results) if ok]
        accepted += [f'{spec.name}={value!r} ({why})' for spec, value, why in taken]
        if taken:
            _set_many(nut, [(spec.name, spec.default) for spec, _, _ in taken])
            if nut.node == 'hardware_interface' and nut.state:
                nut.enter(nut.state)    # a bad value may have failed the link
    n = len(accepted)
    shown = '; '.join(accepted[:6]) + (f'; ... {n - 6} more' if n > 6 else '')
    return Row('4', f'bad parameters: {label}', corrupted=n, alive=alive(nut.proc),
               safe=n == 0 and nut.ended == 0,
               note=f'{tried} tried, {n} accepted' + (f': {shown}' if n else ''),
               data={'accepted': n, 'ended': nut.ended, 'details': accepted + details})


def _record_bag(observer, tmp):
    """A short bag for the player (the recorder writes one from the bench's commands)."""
    out = pathlib.Path(tmp) / 'played'
    rec = start_node('bag_recorder', [f'output:={out}', 'discovery_period:=0.1'], cwd=tmp)
    observer.reference = 0.1
    wait_until(lambda: rec.wait_for_line(lambda line: 'joint_command' in line, 0.0)
               is not None, 15.0, 0.1)
    time.sleep(3.0)
    observer.reference = None
    stop_all(rec)
    return out.exists()


def run_parameters(observer):
    rows = Rows()
    tmp = tempfile.mkdtemp(prefix='bsv_params_')
    _record_bag(observer, tmp)
    for node, state in [('simulator', None), ('controller', None),
                        ('hardware_interface', 'inactive'), ('hardware_interface', 'active'),
                        ('bag_recorder', None), ('bag_player', None)]:
        label = node + (f' ({state})' if state else '')
        nut = NodeUnderTest(observer, node, state, tmp)
        try:
            if not alive(nut.proc):
                rows.append(Row('4', f'bad parameters: {label}', alive=False,
                                note='did not start: ' + nut.proc.output()[-200:]))
                continue
            rows.append(parameters_row(nut, label))
        except Exception as exc:    # noqa: B902 - a broken trial is a row
            rows.append(Row('4', f'bad parameters: {label}', note=f'failed: {exc!r}'))
        finally:
            nut.close()
    return rows


# ---- section 5

def _parameter_requests():
    """(label, type, service, request): the parameter services with what is not a parameter."""
    odd = ['', 'no.such.parameter', '.', '..', '*', 'a' * 300, '\u00e9', '/' * 5]

    def value(t, **kw):
        return ParameterValue(type=t, **kw)
    sets = {
        'unknown names, no value': [Parameter(name=n, value=value(ParameterType.PARAMETER_NOT_SET))
                                    for n in odd[:3]],
        'unknown names, a double': [Parameter(name=n, value=value(
            ParameterType.PARAMETER_DOUBLE, double_value=1.0)) for n in odd[:3]],
        'use_sim_time as a string': [Parameter(name='use_sim_time', value=value(
            ParameterType.PARAMETER_STRING, string_value='yes'))],
        'type id 200': [Parameter(name='use_sim_time', value=value(200))],
        'type id 255, unknown name': [Parameter(name='no.such', value=value(255))],
    }
    out = [
        ('get_parameters, odd names', GetParameters, 'get_parameters',
         GetParameters.Request(names=odd)),
        ('get_parameter_types, odd names', GetParameterTypes, 'get_parameter_types',
         GetParameterTypes.Request(names=odd)),
        ('describe_parameters, odd names', DescribeParameters, 'describe_parameters',
         DescribeParameters.Request(names=odd)),
        ('list_parameters, odd prefixes, depth 2^64-1', ListParameters, 'list_parameters',
         ListParameters.Request(prefixes=odd, depth=2 ** 64 - 1)),
    ]
    for label, params in sets.items():
        out.append((f'set_parameters, {label}', SetParameters, 'set_parameters',
                    SetParameters.Request(parameters=params)))
        out.append((f'set_parameters_atomically, {label}', SetParametersAtomically,
                    'set_parameters_atomically',
                    SetParametersAtomically.Request(parameters=params)))
    return out


def services_row(nut, label):
    calls, unanswered, ended_at = 0, 0, []
    obs = nut.observer

    def call(srv, name, request, label=None):
        nonlocal calls, unanswered
        if nut.dead:
            return None
        calls += 1
        r = obs.call(srv, f'{nut.node}/{name}', request, CALL_S)
        if r is None:
            unanswered += 1
        if nut.ensure(answered=r is not None):
            ended_at.append(label or name)
        return r

    for what, srv, name, request in _parameter_requests():
        call(srv, name, request, what)
    if nut.node == 'controller':
        for data in (True, True, False, False, True, False, True):
            call(SetBool, 'enable', SetBool.Request(data=data))
    if nut.node in ('bag_recorder', 'bag_player'):
        names = ['pause', 'pause', 'resume', 'resume', 'pause', 'resume']
        if nut.node == 'bag_recorder':
            names += ['split', 'pause', 'split', 'split', 'resume', 'split']
        for name in names:
            call(Trigger, name, Trigger.Request())
    if nut.node == 'hardware_interface':
        for srv, name in ((GetState, 'get_state'), (GetAvailableStates, 'get_available_states'),
                          (GetAvailableTransitions, 'get_available_transitions'),
                          (GetAvailableTransitions, 'get_transition_graph')):
            call(srv, name, srv.Request())
        restarts = 0
        for state in ('unconfigured', 'inactive', 'active'):
            if not nut.enter(state):
                ended_at.append(f'... could not enter {state}')
                continue
            for tid in range(256):
                before = nut.ended
                r = call(ChangeState, 'change_state',
                         ChangeState.Request(transition=Transition(id=tid)))
                if nut.ended > before:
                    ended_at[-1] = f'change_state id {tid} in {state}'
                    restarts += 1
                    if restarts > 12:
                        ended_at.append('... gave up: the node kept ending')
                        break
                    nut.enter(state)
                elif r is not None and r.success:
                    if nut.get_state() == State.PRIMARY_STATE_FINALIZED:
                        stop_all(nut.proc)   # shut down as asked: a new process for the next
                        nut.start()
                    nut.enter(state)
            else:
                continue
            break
    ended = len([e for e in ended_at if not e.startswith('...')])
    return Row('5', f'bad requests: {label}', alive=alive(nut.proc), safe=ended == 0,
               note=f'{calls} requests, {unanswered} unanswered, node ended {ended}x'
                    + (f': {"; ".join(ended_at[:5])}' + (' ...' if len(ended_at) > 5 else '')
                       if ended_at else ''),
               data={'ended': ended, 'details': ended_at[5:]})


def run_services(observer):
    rows = Rows()
    tmp = tempfile.mkdtemp(prefix='bsv_services_')
    _record_bag(observer, tmp)
    for node in ('simulator', 'controller', 'hardware_interface', 'bag_recorder',
                 'bag_player'):
        nut = NodeUnderTest(observer, node, None, tmp)
        try:
            if not alive(nut.proc):
                rows.append(Row('5', f'bad requests: {node}', alive=False,
                                note='did not start: ' + nut.proc.output()[-200:]))
                continue
            rows.append(services_row(nut, node))
        except Exception as exc:    # noqa: B902 - a broken trial is a row
            rows.append(Row('5', f'bad requests: {node}', note=f'failed: {exc!r}'))
        finally:
            nut.close()
    return rows
