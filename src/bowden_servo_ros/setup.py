"""Installs the ROS-free core, the nodes and the commands in the ament layout."""

from glob import glob
import os

from setuptools import find_packages, setup

PACKAGE = 'bowden_servo_ros'
HERE = os.path.dirname(os.path.abspath(__file__))
# The workspace's top-level config/ is the package's: installed to share/<pkg>/config.
CONFIG = os.path.relpath(os.path.join(HERE, '..', '..', 'config'), HERE)

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob(os.path.join(CONFIG, '*.yaml'))
                                              + glob(os.path.join(CONFIG, '*.xml')))),
        ('share/' + PACKAGE + '/config/security',
         sorted(glob(os.path.join(CONFIG, 'security', '*.policy.xml')))),
        ('share/' + PACKAGE + '/launch', sorted(glob('launch/*.launch.xml'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='bowden_servo developers',
    maintainer_email='dev@bowden-servo.invalid',
    description='A Bowden-tube NiTi SMA actuator as a ROS 2 rotary servo.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'simulator = bowden_servo_ros.nodes.simulator_node:main',
            'controller = bowden_servo_ros.nodes.controller_node:main',
            'excite = bowden_servo_ros.nodes.excite_node:main',
            'estimator = bowden_servo_ros.nodes.estimator_node:main',
            'identify = bowden_servo_ros.tools.identify:main',
            'characterise = bowden_servo_ros.tools.characterise:main',
            'lpv_table = bowden_servo_ros.tools.lpv_table:main',
            'servo_demo = bowden_servo_ros.tools.servo_demo:main',
            'analyse_bag = bowden_servo_ros.tools.analyse_bag:main',
            'mcu_emulator = bowden_servo_ros.tools.mcu_emulator:main',
            'hardware_interface = bowden_servo_ros.nodes.hardware_interface_node:main',
            'bag_recorder = bowden_servo_ros.nodes.bag_recorder_node:main',
            'bag_player = bowden_servo_ros.nodes.bag_player_node:main',
            'bag_reindex = bowden_servo_ros.tools.bag_reindex:main',
            'security_policy = bowden_servo_ros.tools.security_policy:main',
        ],
    },
)
