"""Plain array functions for rigid transforms and poses."""
