"""The NSB controller (paper §II–IV): escort tasks, composition, saturation, unicycle output.

``Controller(lab).step(poses, target)`` returns a ``ControlOutput`` with the wheel speeds and the
telemetry; ``tasks``, ``nsb``, ``saturation``, ``pinv`` and ``unicycle`` are its parts and
``dense`` a plain dense reference used by the tests and the benchmark.
"""
