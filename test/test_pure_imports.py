"""The pure cores and the contract load no ROS module (DESIGN rule 1), each in a fresh interpreter.

A core that pulls rclpy or std_msgs in, even through one stray import of the
codec, cannot be used or benchmarked without a sourced ROS install, and pays
the import time of the ROS Python stack. Each module is imported alone in a
child process; a finder placed first on ``sys.meta_path`` records, for the
first ROS module asked for, the chain of modules being imported at that
moment, so a failure says which import pulled ROS in.
"""

from __future__ import annotations

import json

import pytest
from bounded import run_python

ROS_PREFIXES = ('rclpy', 'std_msgs', 'rosidl', 'rpyutils', 'rmw')
PURE = ['msg_bridge.contract', 'msg_bridge.transitions', 'msg_bridge.spec', 'rl_agent.algorithms',
        'rl_agent.evaluation', 'rl_env_sim.envs', 'rl_env_sim.session']
CHILD = '''
import importlib, json, sys, traceback

PREFIXES = {prefixes!r}


class Witness:
    """Records who imports the first ROS module; finds nothing itself."""

    chain = None

    def find_spec(self, name, path=None, target=None):
        if Witness.chain is None and name.startswith(PREFIXES):
            modules = [frame.f_globals.get('__name__') for frame, _ in traceback.walk_stack(None)
                       if frame.f_code.co_name == '<module>']
            Witness.chain = [module for module in reversed(modules) if module not in (None, '__main__')] + [name]
        return None


sys.meta_path.insert(0, Witness())
importlib.import_module({module!r})
loaded = sorted(name for name in sys.modules if name.startswith(PREFIXES))
print(json.dumps({{'loaded': loaded, 'chain': Witness.chain}}))
'''


def loaded_by(module: str) -> dict:
    result = run_python(CHILD.format(prefixes=ROS_PREFIXES, module=module), timeout=60.0)
    assert result.returncode == 0, f'import {module} failed: {result.stderr[-2000:]}'
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize('module', PURE)
def test_a_pure_module_loads_no_ros_module(module):
    found = loaded_by(module)
    chain = ' -> '.join(found['chain'] or [])
    assert found['loaded'] == [], f'import {module} loads {found["loaded"][:5]}, through {chain}'


def test_the_witness_names_the_chain_that_pulls_ros_in():
    found = loaded_by('msg_bridge.codec')  # the codec is where ROS types belong
    assert 'std_msgs.msg' in found['loaded']
    assert found['chain'][0] == 'msg_bridge.codec' and found['chain'][-1].startswith(ROS_PREFIXES)
