"""Symbolic derivation (SymPy only) of the Hu & Yang mobile-robot controller.

Data flows one way: a :class:`~derivation.model.RobotModel` (data) is turned
into derived quantities by :func:`derive`; :mod:`derivation.export` writes
them as documents and JSON; the numeric toolbox generates code from them.
"""
from .model import Force, RigidBody, RobotModel, Torque, coordinate  # noqa: F401
