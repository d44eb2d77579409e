"""The live terminal monitor: a bus-fed model of the lab (``model``), its session (``client``),
rich renderings (``render``) and the textual dashboard (``app``)."""
