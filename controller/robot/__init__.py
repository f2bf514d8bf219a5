"""Robots behind one small protocol: the simulator and the fieldbus driver are equal
implementations."""
