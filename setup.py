from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'ros2_rl'
EXECUTABLES = {
    'env_sim': 'rl_env_sim.node:main',
    'learner': 'rl_agent.learner_node:main',
    'replay_buffer': 'rl_agent.replay_node:main',
    'recorder': 'msg_bridge.bags.recorder_node:main',
    'player': 'msg_bridge.bags.player_node:main',
    'bag': 'msg_bridge.bags.cli:main',
    'fitted_q': 'rl_agent.fitted_q_cli:main',
    'robot_sim': 'rl_env_sim.robot_sim:main',
    'spec_bridge': 'msg_bridge.spec_bridge_node:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench', 'bench.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*.yaml'))),
    ],
    install_requires=['setuptools', 'numpy', 'PyYAML', 'gymnasium', 'rosbags'],
    zip_safe=True,
    maintainer='ros2_rl developers',
    maintainer_email='ros2_rl@example.com',
    description='Reinforcement learning as ordinary ROS 2 nodes.',
    license='Apache-2.0',
    python_requires='>=3.10',
    entry_points={
        'console_scripts': [f'{name} = {target}' for name, target in EXECUTABLES.items()],
    },
)
