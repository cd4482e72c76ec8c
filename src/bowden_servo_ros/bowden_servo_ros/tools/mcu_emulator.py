"""``mcu_emulator``: the servo's microcontroller, emulated on a pty, for tests and bench work.

Prints the port's path as the first line of stdout (and again after each replug); the
hardware_interface node opens it like the real /dev/ttyACM0. With ``--link PATH`` the path is
also a symlink to the port, removed on exit, so stopping and starting the emulator again with
the same link is an unplug and a replug. Exits cleanly on SIGINT and SIGTERM.

``--channels N`` (1..6) emulates a board with N heater channels (protocol version 4), each with
its own plant (the same parameters) and potentiometer; ``--pot-fault-channel`` picks the
channel whose potentiometer ``--pot-fault`` breaks.
"""

import argparse
import signal
import sys
import threading

from bowden_servo_ros.core.errors import BowdenServoError
from bowden_servo_ros.core.link.mcu_emulator import EmulatorFaults, McuEmulator
from bowden_servo_ros.core.link.protocol import MAX_CHANNELS
from bowden_servo_ros.core.model.plant import Potentiometer, PotentiometerParameters
from bowden_servo_ros.core.model.truth import TruthParameters, TruthPlant


def _probability(text):
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f'{text} is not a probability in [0, 1]')
    return value


def _seconds(text):
    value = float(text)
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f'{text} is not a time >= 0 s')
    return value


def _channels(text):
    value = int(text)
    if not 1 <= value <= MAX_CHANNELS:
        raise argparse.ArgumentTypeError(f'{text} is not a channel count in [1, {MAX_CHANNELS}]')
    return value


def build_parser():
    parser = argparse.ArgumentParser(
        prog='mcu_emulator',
        description='Emulate the Bowden servo microcontroller (firmware/PROTOCOL.md) on a pty.')
    parser.add_argument('--link', metavar='PATH',
                        help='also make PATH a symlink to the port (removed on exit)')
    parser.add_argument('--seed', type=int, default=0, help='random seed of noise and faults')
    parser.add_argument('--channels', type=_channels, default=1, metavar='N',
                        help=f'heater channels, 1..{MAX_CHANNELS} (default %(default)s; 2 or '
                        'more speak SET_DUTY_N and FEEDBACK_N)')
    plant = parser.add_argument_group('plant')
    plant.add_argument('--supply-voltage', type=float, default=TruthParameters.supply_voltage,
                       metavar='V', help='heater supply voltage (default %(default)s V)')
    plant.add_argument('--ambient-temperature', type=float,
                       default=TruthParameters.ambient_temperature, metavar='DEGC',
                       help='ambient temperature (default %(default)s degC)')
    plant.add_argument('--bare-wire', action='store_true',
                       help='the wire in still air, without its PTFE tube')
    plant.add_argument('--pot-noise', type=float, default=PotentiometerParameters.noise_counts,
                       metavar='COUNTS', help='potentiometer noise, standard deviation')
    faults = parser.add_argument_group('faults')
    faults.add_argument('--garbage-rate', type=_probability, default=0.0, metavar='P',
                        help='probability of random bytes before an outgoing frame')
    faults.add_argument('--drop-rate', type=_probability, default=0.0, metavar='P',
                        help='probability that an outgoing frame is dropped')
    faults.add_argument('--corrupt-rate', type=_probability, default=0.0, metavar='P',
                        help='probability that one byte of an outgoing frame is changed')
    faults.add_argument('--rx-drop-rate', type=_probability, default=0.0, metavar='P',
                        help='probability that an incoming frame is ignored')
    faults.add_argument('--freeze-after', type=_seconds, metavar='S',
                        help='the MCU stops sending and reading after S seconds')
    faults.add_argument('--freeze-for', type=_seconds, metavar='S',
                        help='... and resumes S seconds later (default: never)')
    faults.add_argument('--reset-after', type=_seconds, metavar='S',
                        help='the MCU resets (brown-out) after S seconds')
    faults.add_argument('--unplug-after', type=_seconds, metavar='S',
                        help='the port vanishes after S seconds')
    faults.add_argument('--replug-after', type=_seconds, metavar='S',
                        help='... and comes back (MCU rebooted) S seconds after the unplug')
    faults.add_argument('--pot-fault', choices=('open', 'shorted'),
                        help='the potentiometer reads open or shorted ...')
    faults.add_argument('--pot-fault-after', type=_seconds, default=0.0, metavar='S',
                        help='... from S seconds on (default %(default)s)')
    faults.add_argument('--pot-fault-channel', type=int, default=0, metavar='I',
                        help='... on channel I (default %(default)s)')
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        params = TruthParameters(supply_voltage=args.supply_voltage,
                                 ambient_temperature=args.ambient_temperature,
                                 has_tube=not args.bare_wire)
        potentiometer = Potentiometer(PotentiometerParameters(noise_counts=args.pot_noise),
                                      seed=args.seed)
        faults = EmulatorFaults(
            garbage_rate=args.garbage_rate, drop_rate=args.drop_rate,
            corrupt_rate=args.corrupt_rate, rx_drop_rate=args.rx_drop_rate,
            freeze_after=args.freeze_after, freeze_for=args.freeze_for,
            reset_after=args.reset_after, unplug_after=args.unplug_after,
            replug_after=args.replug_after, pot_fault=args.pot_fault,
            pot_fault_after=args.pot_fault_after, pot_fault_channel=args.pot_fault_channel)
        if args.pot_fault_channel >= args.channels:
            print(f'mcu_emulator: --pot-fault-channel {args.pot_fault_channel} is not a channel '
                  f'of {args.channels}', file=sys.stderr)
            return 2
    except BowdenServoError as exc:
        print(f'mcu_emulator: {exc}', file=sys.stderr)
        return 2

    def announce(path):
        print(path, flush=True)

    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    emulator = McuEmulator(plant=TruthPlant(params), potentiometer=potentiometer,
                           faults=faults, link_path=args.link, seed=args.seed,
                           on_port=announce, channels=args.channels)
    try:
        emulator.run(stop_event=stop)
    except OSError as exc:
        print(f'mcu_emulator: {exc}', file=sys.stderr)
        return 1
    finally:
        emulator.stop()
    return 0


if __name__ == '__main__':
    sys.exit(main())
