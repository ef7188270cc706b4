"""Parameter names a node does not have: warned about by name, one line each, and the node still serves.

ROS semantics: an override nobody declares is no error, so the node starts with
its default; the warning is what tells the user the value went nowhere.
"""

from __future__ import annotations

import re

import pytest
from rcl_interfaces.srv import GetParameters
from std_srvs.srv import Trigger

from rl_agent.processes import NodeProcess, executable

PARAMS_FILES = {
    'node-name key': 'env_sim:\n  ros__parameters:\n    num_env: 4\n',
    '/** key': '/**:\n  ros__parameters:\n    num_env: 4\n',
}


def warnings(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith('[WARN]')]


def serves_with_default_num_envs(probe) -> None:
    assert probe.call(Trigger, '/env_sim/reset', Trigger.Request()).success
    values = probe.call(GetParameters, '/env_sim/get_parameters', GetParameters.Request(names=['num_envs'])).values
    assert values[0].integer_value == 1  # the misspelled value went nowhere


@pytest.mark.parametrize('key', sorted(PARAMS_FILES))
def test_a_params_file_typo_is_one_warning_and_the_node_serves(key, probe, ros_env, tmp_path):
    params = tmp_path / 'params.yaml'
    params.write_text(PARAMS_FILES[key] + 'learner:\n  ros__parameters:\n    alpah: 0.5\n')  # not env_sim's
    node = NodeProcess([executable('env_sim'), '--ros-args', '--params-file', str(params)], ros_env,
                       tmp_path / 'env_sim.log')
    try:
        node.wait_for(r"did you mean 'num_envs'\?", timeout=30)
        serves_with_default_num_envs(probe)
        lines = warnings(node.output())
        assert len(lines) == 1, lines
        assert re.search(r"\[env_sim\]: unknown parameter 'num_env' ignored .*did you mean 'num_envs'\?$", lines[0])
    finally:
        node.stop()


def test_a_command_line_typo_is_one_warning_and_the_node_serves(launch, probe):
    node = launch('env_sim', {'num_env': 64})
    node.wait_for(r"did you mean 'num_envs'\?", timeout=30)
    serves_with_default_num_envs(probe)
    lines = warnings(node.output())
    assert len(lines) == 1 and "unknown parameter 'num_env' ignored" in lines[0], lines


def test_another_algorithms_parameter_is_named_as_such(launch):
    node = launch('learner', {'algorithm': 'q_learning', 'hidden_units': 8, 'gamma': 0.9})
    node.wait_for('ignored: declared only', timeout=30)
    lines = warnings(node.output())
    assert len(lines) == 1 and "parameter 'hidden_units' ignored: declared only with algorithm:=" in lines[0], lines


def test_eval_mode_logs_no_exploration_rate(launch, tmp_path):
    """Eval acts greedily: its progress lines name no epsilon (nor updates), which train's do."""
    launch('env_sim', {'env': 'hallway'})
    policy = str(tmp_path / 'policy')
    trainer = launch('learner', {'max_steps': 300, 'exit_when_done': True, 'policy_path': policy, 'log_every': 5})
    trainer.process.wait(timeout=60)
    assert trainer.process.returncode == 0 and ' epsilon=' in trainer.output()
    evaluator = launch('learner', {'mode': 'eval', 'policy_path': policy, 'log_every': 5})
    evaluator.wait_for(r'episodes=\d+ steps=\d+ mean_return=', timeout=30)
    evaluator.interrupt(timeout=5)
    assert 'epsilon' not in evaluator.output() and 'updates=' not in evaluator.output()


NODE_KEYS = [  # (key of the file's one entry, the node's namespace)
    ('env_sim', ''), ('/env_sim', ''), ('/**', ''), ('envsim', ''),
    ('env_sim', '/robot1'), ('/robot1/env_sim', '/robot1'), ('/**/env_sim', '/robot1'), ('/*/env_sim', '/robot1'),
    ('/*', ''), ('/*', '/robot1'), ('/robot1/*', '/robot1'), ('/robot2/env_sim', '/robot1'), ('/**/env_si', ''),
]


@pytest.mark.parametrize(('key', 'namespace'), NODE_KEYS)
def test_a_params_file_with_no_entry_for_the_node_is_one_warning_exactly_when_rclpy_reads_none_of_it(
        key, namespace, probe, ros_env, tmp_path):
    # The ground truth is rclpy itself: whether the node's num_envs is the file's 4 or the default 1.
    params = tmp_path / 'params.yaml'
    params.write_text(f'{key}:\n  ros__parameters:\n    num_envs: 4\n')
    remap = ['-r', f'__ns:={namespace}'] if namespace else []
    node = NodeProcess([executable('env_sim'), '--ros-args', *remap, '--params-file', str(params)], ros_env,
                       tmp_path / 'env_sim.log')
    try:
        assert probe.call(Trigger, f'{namespace}/env_sim/reset', Trigger.Request()).success
        values = probe.call(GetParameters, f'{namespace}/env_sim/get_parameters',
                            GetParameters.Request(names=['num_envs'])).values
        read = values[0].integer_value == 4
        lines = warnings(node.output())
        assert (lines == []) == read, lines
        if not read:
            assert len(lines) == 1 and f'params file {params}: no entry for this node' in lines[0], lines
            assert f"'/{key.lstrip('/')}'" in lines[0] and f"'{namespace}/env_sim'" in lines[0], lines
    finally:
        node.stop()
