"""The worker process: the backend behind stdin/stdout, locally or on a GPU host.

protocol.py  the framed messages (numpy only)
client.py    WorkerClient, used by the Blender add-on (numpy only, no torch)
server.py    the long-lived `yonosplat worker` process
"""
