"""controller: nominal model, impedance laws (5), (7), (10), NRIC (18), (24); the daemon
(its loop runs any ``controller.api.Controller``) and its recorder.

The control law is pure numpy + Pinocchio: time and period are passed in, never read
from a clock. Never imports ``sim_target``; sees only the controller view of a scenario.
"""
