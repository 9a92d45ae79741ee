"""Deliverables: what tunnel engineers take away from a solve."""
