"""ament_python package setup for lyap_monitor (pip and colcon)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "lyap_monitor"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench"]),
    package_data={PACKAGE: ["systems/assets/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        # The README's example robots and controller specs, for `$(ros2 pkg prefix lyap_monitor)/share/...`.
        (f"share/{PACKAGE}/models", sorted(glob("test/models/*.xml") + glob("test/models/*.urdf"))),
        (f"share/{PACKAGE}/specs", sorted(glob("bench/specs/*.yaml"))),
    ],
    python_requires=">=3.11",
    install_requires=[
        "numpy>=1.26,<3",
        "jax>=0.10.2,<0.12",
        "jaxlib>=0.10.2,<0.12",
        "mujoco==4.0.1",
        "mujoco-mjx==3.17.0",
        "optax>=0.2.4,<0.3",
        "matplotlib>=3.8,<4",
        "pyyaml>=6,<7",
        "rosbags>=0.11,<0.12",
        "tqdm>=4.66,<5",
    ],
    extras_require={
        # A real ROS 2 Jazzy install brings rclpy and the messages itself.
        "ros": ["ros-jazzy-rclpy[fastrtps]>=7.1,<7.2", "ros-jazzy-common-interfaces>=5.3,<5.4"],
        "test": ["pytest>=8,<10", "hypothesis>=6.100,<7", "colcon-common-extensions>=0.3,<0.4"],
        # Peers compared in bench/spectrum_vs_peers.py.
        "bench": ["lyapax>=0.3,<0.4", "pynamicalsys>=1.7,<2"],
    },
    zip_safe=True,
    maintainer="lyap_monitor developers",
    maintainer_email="dev@lyap-monitor.local",
    description="Lyapunov-exponent robustness monitoring for ROS 2 robots (MuJoCo MJX).",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "lyap = lyap_monitor.cli:main",
            "simulator = lyap_monitor.nodes.simulator:main",
            "monitor = lyap_monitor.nodes.monitor:main",
            "optimizer = lyap_monitor.nodes.optimizer:main",
            "recorder = lyap_monitor.nodes.recorder:main",
        ],
    },
)
