"""Benches: in-process, on the bus, decision cost, two hosts, hostile traffic; and their
tables."""
