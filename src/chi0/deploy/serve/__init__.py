"""Transport: a `Policy` behind openpi's websocket protocol and in front of it.

`server.py` (`PolicyServer`, `chi0 serve`) answers requests, `requests.py` turns one into the
policy's arguments (the key mapping and checks are `chi0.observation`'s), `guard.py` holds the
worker thread, the connection guard and the watchdog, `codec.py` the bounded msgpack codec,
`client.py` the `WebsocketPolicy` client and `inference_process.py` the wall-clock inference
child process `chi0 deploy` runs a checkpoint in.
"""
