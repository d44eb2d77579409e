"""The Khepera II model every side shares: the serial protocol's codec (``protocol``), its speed
and encoder units and limits (``units``), and the kinematics of the control point P
(``kinematics``). The driver speaks it to real robots, the emulator answers it, the world and
the controller compute with it; none of them owns it."""
