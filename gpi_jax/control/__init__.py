"""Closed-loop control: the controller protocol, table policies, the shared simulator and its plots."""
