"""ament_python package setup for semsafe_ros.

On a robot: `colcon build --packages-select semsafe_ros` (apt ROS 2 Jazzy), then
`ros2 run semsafe_ros <node>`; setup.cfg puts the node executables in
lib/semsafe_ros. On a machine without apt ROS: `scripts/setup.sh`.
"""
from glob import glob

from setuptools import find_packages, setup

package_name = 'semsafe_ros'

# Each ROS node gets its own executable (ros2 run semsafe_ros <name>).
NODES = {
    'gaussian_mapper': 'semsafe_ros.ros.mapper_node:main',
    'semantic_labeler': 'semsafe_ros.ros.labeler_node:main',
    'barrier_node': 'semsafe_ros.ros.barrier_node:main',
    'cbf_controller': 'semsafe_ros.ros.controller_node:main',
    'astar_planner': 'semsafe_ros.ros.planner_node:main',
    'sim_robot': 'semsafe_ros.ros.sim_node:main',
}

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.json')),
        ('share/' + package_name + '/scripts', glob('scripts/*.sh')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='semsafe_ros maintainers',
    maintainer_email='maintainers@semsafe-ros.org',
    description='Semantic, risk-aware safe navigation in 3D Gaussian Splatting maps',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [f'{name} = {target}' for name, target in NODES.items()]
        + ['semsafe = semsafe_ros.cli:main'],
    },
)
