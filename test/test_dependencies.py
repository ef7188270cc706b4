"""Every import of the product and of the tests is declared, in package.xml and in setup.py, and nothing more.

A ROS user installs with rosdep from package.xml, a pip user from setup.py or requirements.txt; a dependency
missing from one of them shows up only on somebody else's machine. So the imports (read with ast, lazy ones
included) are the ground truth: a ROS package (one the ament index lists) is a depend of package.xml; any other
distribution (the installed metadata maps import names to it) is in setup.py's RUNTIME (tests: its TEST extra;
a product module listed in OPTIONAL: the extra named there, which only its users install),
pinned in requirements.txt, and named in package.xml by its rosdep key, or listed in package.xml's
"no rosdep key" comment when rosdistro has none.
"""

from __future__ import annotations

import ast
import functools
import importlib.metadata
import os
import re
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ('msg_bridge', 'rl_env_sim', 'rl_agent')
# Distribution -> rosdep key, looked up in ros/rosdistro rosdep/python.yaml (commit 8468e88, August 2026);
# None: rosdistro has no key, so the distribution is pip-only and package.xml says so in a comment.
ROSDEP_KEYS: dict[str, str | None] = {
    'setuptools': 'python3-setuptools',
    'numpy': 'python3-numpy',
    'pyyaml': 'python3-yaml',
    'mcap': None,
    'mcap-ros2-support': 'mcap-ros2-support',
    'lz4': None,
    'zstandard': None,
    'rosbags': 'python3-rosbags-pip',
    'gymnasium': 'python3-gymnasium-pip',
    'scikit-learn': 'python3-sklearn',
    'threadpoolctl': None,  # not in rosdistro's rosdep/python.yaml
    'scipy': 'python3-scipy',
    'tqdm': 'python3-tqdm',
    'matplotlib': 'python3-matplotlib',
    'tensorboard': 'python3-tensorboard-pip',
    'pytest': 'python3-pytest',
    'pytest-xdist': 'python3-pytest-xdist',
    'hypothesis': 'python3-hypothesis',
    'colcon-core': 'python3-colcon-common-extensions',
    'colcon-ros': 'python3-colcon-common-extensions',
    'colcon-python-setup-py': 'python3-colcon-common-extensions',
    'stable-baselines3': 'python3-stable-baselines3-pip',
    'torch': 'python3-torch',
    'minari': None,
    'h5py': 'python3-h5py',
}
# Product modules whose imports beyond RUNTIME are an extra of setup.py, named here (pip install ros2_rl[sb3]);
# package.xml, which has no optional depends, lists them as test depends.
OPTIONAL = {'rl_agent/sb3_vec_env.py': 'SB3', 'msg_bridge/bags/to_minari.py': 'MINARI',
            'msg_bridge/bags/to_d3rlpy.py': 'D3RLPY'}
# Declared although no module imports them, and why.
NOT_IMPORTED = {
    'rmw_fastrtps_cpp': 'rl_agent/processes.py and the Makefile select it through RMW_IMPLEMENTATION',
    'pytest-xdist': 'make test runs the suite on three work-stealing workers',
    'colcon-core': 'test_colcon.py runs colcon build',
    'colcon-ros': 'colcon builds the ament_python package through it',
    'colcon-python-setup-py': 'colcon reads setup.py through it',
    'h5py': 'minari writes its HDF5 datasets with it (msg_bridge/bags/to_minari.py asks for that format)',
}


def normalized(distribution: str) -> str:
    """The PEP 503 form, so 'PyYAML' and 'pyyaml' are one name."""
    return re.sub(r'[-_.]+', '-', distribution).lower()


@functools.cache
def distributions() -> dict[str, list[str]]:
    """Import name -> distributions, from the installed metadata (slow to build: once per run)."""
    return importlib.metadata.packages_distributions()


@functools.cache
def imports(paths: tuple[Path, ...]) -> dict[str, set[str]]:
    """Top-level module name -> the files that import it (absolute imports only)."""
    found: dict[str, set[str]] = {}
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                found.setdefault(name.split('.')[0], set()).add(str(path.relative_to(ROOT)))
    return found


def is_ros_package(name: str) -> bool:
    """Listed in an ament index: on AMENT_PREFIX_PATH, or in this interpreter's prefix (the ros-jazzy-* wheels)."""
    prefixes = [*filter(None, os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)), sys.prefix]
    return any((Path(prefix) / 'share/ament_index/resource_index/packages' / name).is_file() for prefix in prefixes)


def setup_lists() -> dict[str, object]:
    """The top-level literals of setup.py (RUNTIME, TEST, EXECUTABLES), read without running setup()."""
    tree = ast.parse((ROOT / 'setup.py').read_text())
    return {
        target.id: ast.literal_eval(node.value)
        for node in tree.body if isinstance(node, ast.Assign)
        for target in node.targets if isinstance(target, ast.Name) and target.id.isupper()
        and isinstance(node.value, (ast.List, ast.Dict))
    }


def package_xml() -> tuple[dict[str, set[str]], set[str]]:
    """package.xml's depends by tag, and the distributions its 'no rosdep key' comment names."""
    text = (ROOT / 'package.xml').read_text()
    depends: dict[str, set[str]] = {}
    for element in ElementTree.fromstring(text):
        depends.setdefault(element.tag, set()).add((element.text or '').strip())
    keyless = set()
    for comment in re.findall(r'<!--\s*no rosdep key:([^(]*?)(?:\(|-->)', text):
        keyless.update(normalized(name) for name in comment.split())
    return depends, keyless


def pinned() -> set[str]:
    """The distributions requirements.txt pins to one version."""
    lines = (ROOT / 'requirements.txt').read_text().splitlines()
    return {normalized(line.split('==')[0].strip()) for line in lines if '==' in line and not line.startswith('#')}


def product_files() -> tuple[Path, ...]:
    """The product's modules but the OPTIONAL ones, and setup.py."""
    paths = sorted(path for package in PRODUCT for path in (ROOT / package).rglob('*.py'))
    return (*(path for path in paths if str(path.relative_to(ROOT)) not in OPTIONAL), ROOT / 'setup.py')


def suite_files() -> tuple[Path, ...]:
    return tuple(sorted((ROOT / 'test').glob('*.py')))


def undeclared(found: dict[str, set[str]], local: set[str], xml: set[str], python: set[str],
               keyless: set[str]) -> list[str]:
    """One line per import that is not declared, naming the module, a file importing it and the missing entry."""
    problems = []
    for module, files in sorted(found.items()):
        where = f'{module} (imported by {sorted(files)[0]})'
        if module in sys.stdlib_module_names or module in local:
            continue
        if is_ros_package(module):
            problems += [] if module in xml else [f'{where}: no depend in package.xml']
            continue
        candidates = [normalized(name) for name in distributions().get(module, [])]
        if not candidates:
            problems.append(f'{where}: no installed distribution provides it')
            continue
        distribution = next((name for name in candidates if name in python), candidates[0])
        key = ROSDEP_KEYS.get(distribution, '')
        if distribution not in python:
            problems.append(f'{where}: {distribution} missing from setup.py')
        if key == '':
            problems.append(f'{distribution}: look its rosdep key up in rosdistro and add it to ROSDEP_KEYS')
        elif key is None and distribution not in keyless:
            problems.append(f'{distribution}: not in package.xml\'s "no rosdep key" comment')
        elif key is not None and key not in xml:
            problems.append(f'{distribution}: rosdep key {key} missing from package.xml')
    return problems


def python_declared(*names: str) -> set[str]:
    lists = setup_lists()
    return {normalized(distribution) for name in names for distribution in lists[name]}


def test_product_imports_are_runtime_dependencies():
    depends, keyless = package_xml()
    xml = depends.get('exec_depend', set()) | depends.get('buildtool_depend', set())
    found = imports(product_files())
    problems = undeclared(found, set(PRODUCT), xml, python_declared('RUNTIME'), keyless)
    assert not problems, '\n'.join(problems)


@pytest.mark.parametrize(('module', 'extra'), sorted(OPTIONAL.items()))
def test_an_optional_modules_imports_are_runtime_or_its_extras_dependencies(module, extra):
    depends, keyless = package_xml()
    xml = depends.get('exec_depend', set()) | depends.get('test_depend', set())
    found = imports((ROOT / module,))
    problems = undeclared(found, set(PRODUCT), xml, python_declared('RUNTIME', extra), keyless)
    assert not problems, '\n'.join(problems)
    used = {normalized(name) for top in found for name in distributions().get(top, [])}
    assert sorted(python_declared(extra) - used - NOT_IMPORTED.keys()) == [], \
        f'in setup.py {extra}, not imported by {module}'
    assert python_declared(extra) <= python_declared('TEST'), f'setup.py TEST lacks {extra}: the tests need it'


def test_test_imports_are_test_or_runtime_dependencies():
    depends, keyless = package_xml()
    xml = depends.get('exec_depend', set()) | depends.get('test_depend', set())
    local = set(PRODUCT) | {path.stem for path in suite_files()}
    found = imports(suite_files())
    problems = undeclared(found, local, xml, python_declared('RUNTIME', 'TEST'), keyless)
    assert not problems, '\n'.join(problems)


@pytest.mark.parametrize(('files', 'extra', 'tag'), [(product_files, 'RUNTIME', 'exec_depend'),
                                                     (suite_files, 'TEST', 'test_depend')])
def test_every_declared_dependency_is_imported(files, extra, tag):
    found = imports(files())
    used = {normalized(name) for module in found for name in distributions().get(module, [])}
    python = python_declared(extra)
    assert sorted(python - used - NOT_IMPORTED.keys()) == [], f'in setup.py {extra}, imported by none of its files'
    keys = {ROSDEP_KEYS.get(name) for name in python}
    depends, keyless = package_xml()
    ros = {name for name in depends.get(tag, set()) if name in found or name in NOT_IMPORTED}
    assert sorted(depends.get(tag, set()) - keys - ros) == [], f'{tag} in package.xml for nothing imported or run'
    assert sorted(keyless - python_declared('RUNTIME', 'TEST')) == [], 'a "no rosdep key" name setup.py lacks'


def test_every_python_dependency_is_pinned():
    # setuptools is the interpreter's build backend, whichever version the venv has
    declared = python_declared('RUNTIME', 'TEST') - {'setuptools'}
    assert sorted(declared - pinned()) == [], 'in setup.py, not pinned in requirements.txt'
