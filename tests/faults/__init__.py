"""Fault-injection tests: real ``teop jdist``/``teop host`` processes hurt by a nemesis."""
