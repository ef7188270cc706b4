"""The ``bag`` command: info and to-npz on a shipped bag, record and play as real processes."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from launch import executable

from msg_bridge.bags import read_steps
from msg_bridge.bags.cli import format_info

BAG = Path(__file__).resolve().parents[1] / 'bags' / 'frozenlake_random'


def test_bag_cli_info_prints_what_ros2_bag_info_prints():
    result = subprocess.run([executable('bag'), 'info', str(BAG)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == 'Files:             frozenlake_random_0.mcap'
    for label in ('Bag size:', 'Storage id:        mcap', 'ROS Distro:        jazzy', 'Duration:', 'Start:',
                  'End:', 'Messages:'):
        assert any(line.startswith(label) for line in lines), label
    assert ('Topic information: Topic: /rl/env_info | Type: std_msgs/msg/String | Count: 1 | '
            'Serialization Format: cdr') in lines


def test_bag_cli_to_npz_writes_the_step_columns(tmp_path):
    out = tmp_path / 'steps.npz'
    result = subprocess.run([executable('bag'), 'to-npz', str(BAG), str(out)], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    arrays = np.load(out)
    steps = read_steps(BAG)
    np.testing.assert_array_equal(arrays['rows'], steps.rows)
    np.testing.assert_array_equal(arrays['observation'], steps.observation)
    assert str(arrays['columns']) == steps.columns


def test_bag_cli_refuses_a_missing_bag_in_one_line(tmp_path):
    result = subprocess.run([executable('bag'), 'info', str(tmp_path / 'nope')], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2
    assert 'nope: no such bag' in result.stderr and 'Traceback' not in result.stderr


@pytest.mark.slow
def test_bag_cli_record_and_play_copy_a_bag(launch, tmp_path):
    copy = tmp_path / 'copy'
    recorder = launch('bag', extra=['record', '-o', str(copy), '/rl/step', '--regex', "''"])
    player = launch('bag', extra=['play', str(BAG), '--rate', '4', '--topics', '/rl/step',
                                  '--wait-for-subscribers', '1'])
    player.process.wait(timeout=60)
    assert player.process.returncode == 0
    recorder.interrupt(timeout=5)
    np.testing.assert_array_equal(read_steps(copy).rows, read_steps(BAG).rows)
    assert 'Topic: /rl/step' in format_info(copy) and '/rl/action' not in format_info(copy)
