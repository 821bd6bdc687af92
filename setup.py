"""ament_python build script for diffdesign_ros."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'diffdesign_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    # Shipped weights: the learned simulator (diffdesign train gns) and the diffusion priors
    # (bench/reproduce_prior.sh).
    package_data={'diffdesign_ros.learned': ['weights/*.pt'],
                  'diffdesign_ros.diffusion': ['weights/*.pt']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config',
         sorted(glob('config/*.yaml') + glob('config/*.xml'))),
        ('share/' + package_name + '/launch', sorted(glob('launch/*.launch.py'))),
    ],
    python_requires='>=3.11',
    install_requires=[
        'setuptools',
        'torch==2.13.0',
        'taichi==1.7.4',
        'warp-lang==1.19.0',
        'numpy==2.4.6',
        'matplotlib==3.11.2',
        'pillow==13.0.0',
        'pyyaml==6.0.4',
        'tqdm==4.70.1',
        'cma==4.5.0',
        'botorch==0.18.1',
    ],
    zip_safe=True,
    maintainer='diffdesign maintainers',
    maintainer_email='diffdesign@example.com',
    description='Diffusion generative inverse design of fluid-shaping tools on ROS 2.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'diffdesign = diffdesign_ros.cli:main',
            'simulator = diffdesign_ros.nodes.simulator_node:main',
            'evaluator = diffdesign_ros.nodes.evaluator_node:main',
            'design_server = diffdesign_ros.nodes.design_server_node:main',
            'prior_trainer = diffdesign_ros.nodes.prior_trainer_node:main',
            'foxglove_bridge = diffdesign_ros.nodes.foxglove_bridge_node:main',
        ],
    },
)
