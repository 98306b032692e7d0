"""``civil-franka``: a libfranka robot (FR3, Panda) behind the civil wire protocol, through
franky (``franky-control``). Never imports torch or pybullet."""
