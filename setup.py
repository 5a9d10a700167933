"""Install the ``beatup`` ROS 2 package (ament_python, src layout).

Dependencies are pinned once, in ``requirements/*.txt``; this file and the Makefile both
read them. ``install_requires`` holds only the pure-Python core so that ``colcon build`` on
a ROS 2 install (where rclpy comes from the distribution) does not ask pip for ROS wheels;
``pip install .[ros]`` adds ROS 2 Jazzy from PyPI for a venv without ROS.
"""

from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = 'beatup'
HERE = Path(__file__).resolve().parent


def requirements(name: str) -> list[str]:
    """Return the pinned requirements listed in ``requirements/<name>.txt``."""
    lines = (HERE / 'requirements' / f'{name}.txt').read_text().splitlines()
    return [line.strip() for line in lines if line.strip() and not line.startswith('#')]


EXECUTABLES = {
    'beatup_paper': 'beatup_sim.tools.paper_cli:main',
    'beatup_demo': 'beatup_control.tools.demo:main',
    'beatup_monitor': 'beatup_control.tools.monitor:main',
    'loom_sim': 'beatup_sim.ros.node:main',
    'beatup_controller': 'beatup_control.ros.node:main',
    'beatup_record': 'beatup_control.tools.record:main',
    'beatup_report': 'beatup_control.tools.report:main',
    'beatup_offline': 'beatup_control.tools.offline_cli:main',
    'beatup_identify': 'beatup_control.tools.identify:main',
    'beatup_stability': 'beatup_control.tools.stability_cli:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    package_dir={'': 'src'},
    packages=find_packages('src'),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*.yaml') + glob('config/*.xml'))),
    ],
    python_requires='>=3.10',
    install_requires=requirements('base'),
    extras_require={'ros': requirements('ros'), 'test': requirements('dev')},
    zip_safe=True,
    maintainer='beatup maintainers',
    maintainer_email='beatup-maintainers@textile-controls.org',
    description='Beat-up mechanism of a narrow loom: simulation and real-time control.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [f'{name} = {target}' for name, target in EXECUTABLES.items()],
    },
)
