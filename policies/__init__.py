"""Everything that decides: comfort, power and reward (with its ``RewardConfig``), the RBC, the
safety guard (with its ``GuardConfig``; it returns safe values in its own terms, ``Setpoints``),
the state features and their building (``features``), and the RL policies (``rl``). It owns the
types it needs and imports only third-party libraries and itself: never ``service`` or
``adapters`` (tests/test_imports.py).
"""
