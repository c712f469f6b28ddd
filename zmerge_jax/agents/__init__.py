"""Policies: reference policies here; learned policies come with the trainer."""
