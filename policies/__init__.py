"""Everything that decides: comfort, power and reward, the RBC, the guard, the RL policies."""
