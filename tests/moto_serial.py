"""moto's S3 server on one thread, for the end-to-end tests.

`moto_server` serves on a thread per request, and moto checks a conditional
put (`If-None-Match: *`, object_store's `PutMode::Create`) and then writes
without a lock, so two racing creates can both succeed: a race in the
emulator, not in the store under test. Served one request at a time, a
conditional put is atomic, as on S3.

Usage: python moto_serial.py HOST PORT
"""

import sys

from moto.moto_server.werkzeug_app import DomainDispatcherApplication, create_backend_app
from werkzeug.serving import run_simple

if __name__ == "__main__":
    host, port = sys.argv[1], int(sys.argv[2])
    run_simple(host, port, DomainDispatcherApplication(create_backend_app), threaded=False)
