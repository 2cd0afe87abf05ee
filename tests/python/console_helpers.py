"""The daemon under test for console_test.py: `lamina serve` on the simulated
rig with a fixed loopback port, data directory and config, started, SIGKILLed
and started again."""

import os
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request


def free_port():
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Daemon:
    def __init__(self, lamina, port, data_dir, log_dir, env, config):
        self.lamina = os.path.abspath(lamina)
        self.config = config
        self.port = port
        self.data_dir = data_dir
        self.log_dir = log_dir
        self.env = env
        self.base = f"http://127.0.0.1:{port}"
        self.proc = None
        self.starts = 0
        self.token = None

    def start(self, deadline_s=60):
        """Starts the daemon and waits (polling, with a deadline) for `/healthz` 200."""
        last = None
        end = time.monotonic() + deadline_s
        while True:
            self.starts += 1
            log = open(os.path.join(self.log_dir, f"daemon-{self.starts}.log"), "wb")
            self.proc = subprocess.Popen(
                [self.lamina, "serve", "--config", self.config, "--listen", f"127.0.0.1:{self.port}", "--data-dir", self.data_dir],
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=self.env)
            log.close()
            while time.monotonic() < end:
                code = self.proc.poll()
                if code is not None:
                    last = f"lamina serve exited with {code} (see daemon-{self.starts}.log)"
                    break
                try:
                    with urllib.request.urlopen(self.base + "/healthz", timeout=2) as r:
                        if r.status == 200:
                            with open(os.path.join(self.data_dir, "token")) as f:
                                self.token = f.read().strip()
                            return
                except (urllib.error.URLError, OSError) as e:
                    last = str(e)
                time.sleep(0.1)
            if time.monotonic() >= end:
                self.stop()
                raise RuntimeError(f"the daemon did not answer /healthz within {deadline_s} s: {last}")
            # Exited early (e.g. the port not yet free after a kill): try again until the deadline.
            time.sleep(0.5)

    def kill(self):
        """SIGKILL, as a power cut would."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=30)

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=15)

    def get(self, path):
        """GET with the bearer token → the body's bytes."""
        req = urllib.request.Request(self.base + path, headers={"Authorization": f"Bearer {self.token}"})
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.read()

    def get_json(self, path):
        """GET with the bearer token → the parsed JSON body."""
        import json
        return json.loads(self.get(path))
