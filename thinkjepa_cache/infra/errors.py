"""The one error boundary of both CLIs: every expected failure is one line on stderr, never a traceback
(`--debug` shows it).

Exit codes: 0 done; 1 a runtime failure (disk full, storage unreachable, corrupt data, non-finite
values, a busy store or run folder) or an interrupt (click's "Aborted!"); 2 a usage or input error
(click's usage line, or a UserError); 3 a build with recorded sample failures.
"""

from __future__ import annotations

import errno
import os
import re
import sys

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b\][^\x07]*\x07")  # terminal control sequences (CSI, OSC)


def plain(text: str) -> str:
    """text without terminal control codes, which libraries put in messages (torch's bold WeightsUnpickler
    lines) and which a log file or a pipe would show as garbage."""
    return ANSI.sub("", text)


class UserError(Exception):
    """A problem with the user's input (config, manifest, store, paths), not a bug: exit 2."""


class RuntimeFailure(Exception):
    """An expected failure of the environment or the data (corrupt chunk, non-finite values, a store
    held by another writer, storage unreachable): one line that says what to do, exit 1."""


class CorruptData(RuntimeFailure):
    """Stored bytes that fail their checksum or do not decode: the message names array, shard and samples;
    `reason` is the short cause (e.g. 'crc32c checksum does not match')."""

    def __init__(self, message: str, reason: str = ""):
        super().__init__(message)
        self.reason = reason or message


class SampleError(Exception):
    """A per-sample failure (missing file, undecodable video, clip too short): recorded, build goes on."""


def storage_problem(e: BaseException, where: str = "") -> str | None:
    """One line for a failure to reach object storage (endpoint down, no such bucket, no credentials,
    access denied), whichever library raised it; None for anything else. The same line from every
    command, because every command reaches storage through the store package and this boundary."""
    seen, cur = set(), e
    at = f"{where}: " if where else ""
    while cur is not None and id(cur) not in seen:  # the root cause may be wrapped (s3fs, aiohttp)
        seen.add(id(cur))
        mod, name = type(cur).__module__ or "", type(cur).__name__
        text = str(cur)
        if name in ("NoCredentialsError", "PartialCredentialsError", "CredentialRetrievalError") or \
                "Unable to locate credentials" in text:
            return (f"{at}object storage refused: no credentials found; set AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY "
                    "(or AWS_PROFILE), or the filesystem's storage options")
        if name in ("EndpointConnectionError", "ConnectTimeoutError", "ClientConnectorError", "ServerDisconnectedError") \
                or (mod.startswith(("aiohttp", "botocore")) and "connect" in text.lower()):
            return (f"{at}object storage unreachable ({text.splitlines()[0][:160]}); check the endpoint "
                    "(AWS_ENDPOINT_URL) and the network, then rerun (committed work is kept)")
        if "NoSuchBucket" in text or "specified bucket does not exist" in text:
            return f"{at}object storage: the bucket does not exist; create it or fix the URL"
        if name in ("InvalidAccessKeyId", "SignatureDoesNotMatch") or "InvalidAccessKeyId" in text or \
                "SignatureDoesNotMatch" in text or ("AccessDenied" in text and mod.startswith(("botocore", "s3fs"))):
            return f"{at}object storage refused the credentials ({text.splitlines()[0][:160]}); check them and the bucket's policy"
        cur = cur.__cause__ or cur.__context__
    return None


def own_message(e: BaseException) -> str:
    """The exception's own message; one re-raised by torch's DataLoader from a worker process carries the
    worker's whole traceback, whose last line is the original `module.Class: message`."""
    text = str(e)
    if "Original Traceback" in text:
        last = [ln for ln in text.splitlines() if ln.strip()][-1]
        head, sep, rest = last.partition(": ")
        return rest if sep and type(e).__name__ in head else last
    return text


def describe(e: BaseException) -> tuple[int, str]:
    """(exit code, one line) for an exception that reached the boundary."""
    if isinstance(e, UserError):
        return 2, own_message(e)
    if isinstance(e, RuntimeFailure):
        return 1, own_message(e)
    line = storage_problem(e)
    if line:
        return 1, line
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        where = f" writing {e.filename}" if e.filename else ""
        return 1, (f"disk full{where}: free space (or point the output elsewhere) and rerun; committed work is kept "
                   "and a build or fit resumes where it stopped")
    if isinstance(e, OSError):
        where = f": {e.filename}" if e.filename else ""
        return 1, f"{e.strerror or type(e).__name__}{where}" + ("" if e.strerror else f" ({e})")
    if isinstance(e, MemoryError) or (isinstance(e, RuntimeError) and any(
            s in str(e) for s in ("can't allocate memory", "not enough memory", "out of memory"))):
        # torch reports a failed allocation as a RuntimeError (DefaultCPUAllocator, CUDA), numpy as MemoryError
        return 1, "out of memory: use a smaller --batch-size (or shard_samples in the pipeline) and rerun"
    first = str(e).splitlines()[0] if str(e) else ""
    return 1, f"unexpected {type(e).__name__}: {first} (this is a bug: rerun with --debug for the traceback and report it)"


ABORTED = "Aborted! (interrupted; committed work is kept: rerun the command to resume)"


def run_cli(app, debug_flag: str = "--debug") -> None:
    """Run a typer app in click's standalone mode (usage errors: click's usage line and exit 2, whichever
    click the installed typer carries) and turn every other exception into one line (`describe`)."""
    debug = debug_flag in sys.argv
    if debug:
        sys.argv.remove(debug_flag)
        os.environ["THINKJEPA_DEBUG"] = "1"  # infra/quiet.py: third-party start-up output shown too
    try:
        app(standalone_mode=True)  # exits itself: typer.Exit(code), click usage errors (2), Ctrl-C (Abort, 1)
    except SystemExit as e:
        # Ctrl-C: click prints "Aborted!" and exits 1; newer typer (0.29 here) turns it into a silent Exit(130).
        # No command of ours exits 130, so that is the interrupt: said in one line, exit 1, whichever typer.
        if e.code == 130:
            print(ABORTED, file=sys.stderr)
            sys.exit(1)
        raise
    except KeyboardInterrupt:  # outside the command (e.g. while typer starts)
        print(ABORTED, file=sys.stderr)
        sys.exit(1)
    except Exception as e:
        if debug:
            raise
        code, line = describe(e)
        print(f"error: {plain(line)}", file=sys.stderr)
        sys.exit(code)
