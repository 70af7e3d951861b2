"""echodrive: obstacle-avoidance policies from a pygame world to a real car.

The top-level package is deliberately tiny so the on-car runtime imports only
numpy, pyserial, python-can and onnxruntime. Subpackages:

- ``echodrive.sim``: the urban world, sensors and Gymnasium environments.
- ``echodrive.train``: Q-learning, SARSA and MLP-SARSA, metrics, export.
- ``echodrive.deploy``: torch-free policy loading and the on-car runtime.
- ``echodrive.firmware_bridge``: wire protocol, links and the device emulator.
"""

__version__ = "0.1.0"
