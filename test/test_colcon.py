"""`colcon build` of the package, and the built executable that `ros2 run` would start."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from launch import NodeProcess

ROOT = Path(__file__).resolve().parents[1]


def copy_sources(destination: Path) -> None:
    """The tracked files only, as a fresh clone would have them."""
    listed = subprocess.run(['git', 'ls-files', '-z'], cwd=ROOT, capture_output=True, check=True).stdout
    for name in filter(None, listed.decode().split('\0')):
        source = ROOT / name
        if source.is_file():
            target = destination / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)


@pytest.mark.slow
def test_colcon_build_installs_executables_that_start_a_node(tmp_path, ros_env):
    copy_sources(tmp_path / 'src' / 'ros2_rl')
    colcon = Path(sys.executable).parent / 'colcon'
    build = subprocess.run(
        [str(colcon), 'build', '--base-paths', 'src'], cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )
    assert build.returncode == 0, build.stdout + build.stderr
    prefix = tmp_path / 'install' / 'ros2_rl'
    for name in ('env_sim', 'learner'):
        assert (prefix / 'lib' / 'ros2_rl' / name).is_file(), name
    assert (prefix / 'share' / 'ros2_rl' / 'package.xml').is_file()
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'ros2_rl').is_file()
    command = f'. {tmp_path}/install/setup.sh && exec {prefix}/lib/ros2_rl/env_sim --ros-args -p env:=hallway'
    node = NodeProcess(['bash', '-c', command], ros_env, tmp_path / 'built_env_sim.log')
    try:
        node.wait_for(r'serving \{"env": "hallway"', timeout=30)
        assert node.interrupt(timeout=5.0) < 5.0
        assert node.process.returncode == 0
    finally:
        node.stop()
