"""The channel between senders and the receiver: pose error, delay, loss and attacks (see perturb.py)."""
