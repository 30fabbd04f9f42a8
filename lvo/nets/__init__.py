"""Networks: the DispNet depth net, the multi-frame pose net, checkpoints and run-time inference.

``NetworkPredictor`` (:mod:`lvo.nets.inference`) is the run-time API the VO pipeline uses.
"""
