"""``civil-record``: human demonstrations (teleoperation and kinesthetic teaching) recorded
through the wire protocol into the dataset format of ``civil-collect``."""
