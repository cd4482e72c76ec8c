"""Point the ROS 2 wheels' cmake exports at this venv's Python and numpy include directories.

The wheels were built on a host whose paths (/opt/python/cp311-cp311/...) are baked into
share/<pkg>/cmake/*Export.cmake; an interface package does not build until they are rewritten.
"""

import pathlib
import re
import sys
import sysconfig

import numpy

BUILD_HOST_PYTHON = re.compile(r'/opt/python/cp3\d+-cp3\d+/include/python3\.\d+')
BUILD_HOST_NUMPY = re.compile(
    r'/opt/python/cp3\d+-cp3\d+/lib/python3\.\d+/site-packages/numpy/_core/include')


def main():
    share = pathlib.Path(sys.prefix) / 'share'
    python_include = sysconfig.get_paths()['include']
    numpy_include = numpy.get_include()
    changed = 0
    for path in share.glob('*/cmake/*Export.cmake'):
        text = path.read_text()
        fixed = BUILD_HOST_NUMPY.sub(numpy_include, text)
        fixed = BUILD_HOST_PYTHON.sub(python_include, fixed)
        if fixed != text:
            path.write_text(fixed)
            changed += 1
    if changed:
        print(f'[setup] rewrote build-host paths in {changed} cmake exports', file=sys.stderr)


if __name__ == '__main__':
    main()
