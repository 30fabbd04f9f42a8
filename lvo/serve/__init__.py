"""The robot-to-server deployment: ``lvo-serve`` runs the pipeline for streaming clients.

* :mod:`~lvo.serve.protocol`: the session's messages over one WebSocket;
* :mod:`~lvo.serve.server`: the aiohttp server (sessions, the live view's routes, limits, tokens,
  a clean stop on SIGTERM);
* :mod:`~lvo.serve.session`: one client's pipeline, frame queue and backpressure;
* :mod:`~lvo.serve.inference`: one set of networks shared by every session (a lock, or batches);
* :mod:`~lvo.serve.client`: stream a sequence or a camera and collect the poses (``lvo-stream``);
* :mod:`~lvo.serve.view`: the live view's page and the frame it shows.
"""
