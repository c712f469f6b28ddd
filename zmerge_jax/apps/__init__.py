"""Commands that need the trainer and the SUMO twin together (``zmerge reproduce``)."""
