"""``bag_reindex``: repair a bag whose recorder was killed, as ``ros2 bag reindex`` would.

    bag_reindex BAG [BAG ...]

BAG is a bag directory or one .mcap file. A recorder killed by SIGKILL (or a power cut)
leaves files without their summary and index, and can leave the end torn; some readers
(rosbags, mcap's indexed reader) then refuse them. This rewrites each file with every whole
chunk it holds, indexed, and metadata.yaml with the counts of what the new files hold
(`core.bags.bag.reindex`). Exit status 0 when every bag was rewritten; 1, with the reason, for
a bag it cannot read at all (that bag is left as it was).
"""

import argparse
import pathlib
import sys

from bowden_servo_ros.core.bags import bag
from bowden_servo_ros.core.errors import BagError


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog='bag_reindex', description='Rewrite bags cut short by a crash as indexed MCAP '
        'files with a true metadata.yaml.')
    parser.add_argument('bags', nargs='+', metavar='BAG',
                        help='bag directory or .mcap file')
    args = parser.parse_args(argv)
    failed = 0
    for path in args.bags:
        try:
            files = bag.reindex(path)
        except BagError as error:
            print(f'bag_reindex: {error}', file=sys.stderr)
            failed += 1
            continue
        for f in files:
            state = 'was indexed' if f.was_indexed else 'had no index (a crash): rewritten'
            print(f'{path}: {f.name}: {f.message_count} messages, {state}')
        print(f'{path}: {sum(f.message_count for f in files)} messages in '
              f'{len(files)} file(s); metadata.yaml rewritten' if len(files) and
              pathlib.Path(path).is_dir() else f'{path}: done')
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
