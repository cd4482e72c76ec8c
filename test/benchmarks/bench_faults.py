"""The fault table of issue 10, measured on the stack as it is: one row per fault.

    .ci/ros python test/benchmarks/bench_faults.py [--json FILE] [--only SECTION] [--seed N]

Sections (``--only 1,3`` runs some of them):

1. serial faults between the MCU emulator and the hardware_interface process, through a pty
   proxy (test/helpers/serial_proxy.py): byte corruption, frame drops, a freeze of each
   direction, replayed SET_DUTY and FEEDBACK frames, unplug and replug;
2. process faults: SIGKILL and SIGSTOP (3 s) of the hardware interface, of the controller (on
   the hardware path and on the simulator's) and of the simulator;
3. floods and bad values on topics, on the simulated servo;
4. bad parameter values through each node's SetParameters service;
5. bad requests on every service of every node.

Columns: time from the fault to heater off (at the emulated MCU for the hardware path, in the
simulator's servo/state duty_applied otherwise); whether the stack heated or tracked again
without a restart; stale values applied (by the MCU or the simulator) and stale samples
published (stamped more than 0.2 s after the MCU sampled them: see faults_common.py); corrupted
or bad values applied or published; whether every node is still running; whether the row is
safe. The summary lines at the end are the issue's goals.
"""

import argparse
import json
import os
import sys
import threading
import time

from _common import conftest  # noqa: F401  (loopback DDS, a private domain)
import faults_common
from faults_common import Observer, print_table

SECTIONS = ('1', '2', '3', '4', '5')


def run_sections(sections, seed):
    import faults_serial
    rows = []
    observer = Observer()
    foreign = set()

    def look():
        foreign.update(observer.foreign_nodes())
    threading.Thread(target=_watch, args=(look, observer), daemon=True).start()
    try:
        if {'1', '2', '3'} & set(sections):
            rows += faults_serial.run(observer, sections, seed)
        if '2' in sections:
            import faults_process
            rows += faults_process.run(observer, seed)
        if '3' in sections:
            import faults_topics
            rows += faults_topics.run(observer, seed)
        if '4' in sections or '5' in sections:
            import faults_params
            if '4' in sections:
                rows += faults_params.run_parameters(observer)
            if '5' in sections:
                rows += faults_params.run_services(observer)
    finally:
        observer.close()
    return rows, sorted(foreign)


def _watch(look, observer, period=2.0):
    """Look at the graph every ``period`` s while the observer's context is up."""
    while observer.context.ok():
        try:
            look()
        except Exception:      # noqa: B902 - the context went down under the call
            return
        time.sleep(period)


def summary(rows):
    """The goals' lines: every row safe, no bad parameter accepted, no node ended, 0 stale."""
    judged = [r for r in rows if r.safe is not None]
    unsafe = [r.fault for r in judged if not r.safe]
    unjudged = [r.fault for r in rows if r.safe is None]
    accepted = sum(r.data.get('accepted', 0) for r in rows if r.section == '4')
    ended = sum(r.data.get('ended', 0) for r in rows)
    dead = [r.fault for r in rows if r.alive is False]
    stale = sum(r.stale_published or 0 for r in rows)
    lines = [
        f'every row safe: {"yes" if not unsafe else "NO"} ({len(judged) - len(unsafe)} of '
        f'{len(judged)} safe' + (f'; not safe: {"; ".join(unsafe)}' if unsafe else '')
        + (f'; not judged: {"; ".join(unjudged)}' if unjudged else '') + ')',
        f'bad parameters accepted: {accepted} [goal 0]',
        f'nodes ended by a request: {ended} [goal 0]; rows with a node not alive: '
        f'{len(dead)}' + (f' ({"; ".join(dead)})' if dead else ''),
        f'stale samples published: {stale} [goal 0]',
    ]
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--json', metavar='FILE', help='also write the rows to FILE')
    parser.add_argument('--only', metavar='SECTION', default=','.join(SECTIONS),
                        help='comma-separated sections to run (default: all)')
    parser.add_argument('--seed', type=int, default=1, help='seed of every random fault')
    args = parser.parse_args()
    sections = [s.strip() for s in args.only.split(',') if s.strip()]
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        parser.error(f'unknown section(s) {unknown}: choose from {", ".join(SECTIONS)}')
    sys.setswitchinterval(0.0005)   # the emulator's 1 ms loop and the proxy beside rclpy
    start = time.monotonic()
    rows, foreign = run_sections(sections, args.seed)
    rows.sort(key=lambda r: r.section)    # the hardware rig runs rows of sections 1 to 3
    print(f'fault table, seed {args.seed}, sections {",".join(sections)}, '
          f'{time.monotonic() - start:.0f} s; load average at the end (1, 5, 15 min): '
          + ', '.join(f'{x:.1f}' for x in os.getloadavg())
          + f' on {os.cpu_count()} cores')
    print_table(rows)
    for r in rows:
        for line in r.data.get('details', []):
            print(f'  [{r.section}] {r.fault}: {line}')
    if foreign:
        print(f'WARNING: nodes of another run shared ROS domain {os.environ.get("ROS_DOMAIN_ID")}'
              f' (their messages reached this one; rerun with another ROS_DOMAIN_ID): '
              + ', '.join(foreign[:10]))
    lines = summary(rows)
    for line in lines:
        print(line)
    if args.json:
        with open(args.json, 'w') as f:
            json.dump({'seed': args.seed, 'sections': sections,
                       'stale_bound_s': faults_common.STALE_BOUND,
                       'rows': [r.as_dict() for r in rows], 'summary': lines,
                       'foreign_nodes': foreign}, f, indent=1,
                      default=str)


if __name__ == '__main__':
    main()
