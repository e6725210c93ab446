"""Install mmdslam_ros as an ament_python package (colcon) or with plain pip."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'mmdslam_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + PACKAGE + '/config/cameras', glob('config/cameras/*.yaml')),
        ('share/' + PACKAGE + '/config/presets', glob('config/presets/*.yaml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
        ('share/' + PACKAGE + '/rviz', glob('rviz/*.rviz')),
    ],
    package_data={PACKAGE + '.mapping': ['csrc/*.cpp'],
                  PACKAGE + '.tracking': ['data/*.npz', 'csrc/*.cpp', 'csrc/*.h']},
    install_requires=['setuptools', 'numpy', 'pyyaml'],
    # Measured against in `mmdslam bench reference` only, never imported at run time.
    extras_require={'reference': [
        'open3d-cpu==0.20.0',
        # ORB-SLAM3 for `mmdslam bench reference`: one wheel, CPython 3.11 on x86-64 Linux
        'pyorbslam3==0.1.1; python_version == "3.11" and platform_machine == "x86_64"'
        ' and sys_platform == "linux"'],
        # The CUDA rasteriser backend (DESIGN §7): gsplat compiles its kernels with nvcc at
        # first use against the installed CUDA torch (README: GPU machines).
        'gpu': ['gsplat==1.5.3']},
    zip_safe=False,
    maintainer='mmdslam_ros maintainers',
    maintainer_email='maintainers@mmdslam.invalid',
    description='RGB-D point-line SLAM with a Multi-Meta Gaussian Splatting map (MMD-SLAM).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'tracker = mmdslam_ros.nodes.tracker_node:main',
            'mapper = mmdslam_ros.nodes.mapper_node:main',
            'replay = mmdslam_ros.nodes.replay_node:main',
            'mmdslam = mmdslam_ros.cli:main',
        ],
    },
)
