"""The ``oscl`` command line.

Research: ``experiment``, ``similarity``, ``features``, ``learn-dictionaries``.
Service: ``serve`` (the labelling service), ``push`` (stream a dataset to it as a
robot would), ``export`` and ``import`` (a stream's labels out and in, over HTTP too),
``users`` and ``keys`` (accounts and robot keys, straight in the store).
"""

from __future__ import annotations

import argparse
import errno
import sys
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any

from oscl_core.exceptions import OsclError

__all__ = ["main"]


def _progress(
    total: int, enabled: bool, desc: str
) -> tuple[AbstractContextManager[Any], Callable[[int], None] | None]:
    """A tqdm bar on a terminal (stderr), nothing otherwise."""
    if not enabled or not sys.stderr.isatty():
        return nullcontext(), None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="obj", dynamic_ncols=True, file=sys.stderr)
    state = {"done": 0}

    def update(done: int) -> None:
        bar.update(done - state["done"])
        state["done"] = done

    return bar, update


def _add_method_params(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("method parameters (paper's names and defaults)")
    g.add_argument("--kernel", choices=("icb", "cosine", "gaussian"), default="icb")
    g.add_argument("--xi", type=float, default=1e-6, help="ICB constant ξ of Eq. 4 (C++: 0)")
    g.add_argument("--sigma", type=float, default=1.0, help="Gaussian σ of Eq. 3")
    g.add_argument("--omega", type=int, default=25, help="ω_min, minimal average cluster size")
    g.add_argument("--q", type=float, default=0.9, help="nearest-center ratio q (Eq. 10)")
    g.add_argument(
        "--tau",
        type=float,
        default=None,
        help="damping τ for both schedules (sets --tau-omega and --tau-q)",
    )
    g.add_argument("--tau-omega", type=float, default=2e-4, help="τ of Eq. 9")
    g.add_argument("--tau-q", type=float, default=2e-4, help="τ of Eq. 10")
    g.add_argument(
        "--selection",
        choices=("ratio", "fraction"),
        default="ratio",
        help="reading of q: the code's similarity ratio or the paper's fraction",
    )
    g.add_argument("--theta", type=float, default=0.009, help="OSC similarity threshold ϑ")
    g.add_argument("--alpha", type=float, default=0.001, help="label propagation α")
    g.add_argument("--epsilon", type=float, default=0.7, help="label propagation ε")
    g.add_argument(
        "--lp-graph",
        choices=("threshold", "star"),
        default="threshold",
        help="osc-lp affinity: all edges of G_ϑ or only center–satellite edges",
    )


def _features_path(args: argparse.Namespace, out: Path) -> str:
    """``--data`` itself, or, for a dataset folder, its features computed into ``out``."""
    if not Path(args.data).is_dir():
        return str(args.data)
    from oscl_core.extraction import compute_features

    folder = _open_folder(args.data)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "features.npz"
    dictionaries = _dictionaries(args)
    bar, update = _progress(len(folder), not args.quiet, f"features ({folder.kind})")
    with bar:
        compute_features(
            folder, dictionaries, target, resolution_deg=args.resolution, progress=update
        )
    return str(target)


def _open_folder(path: str) -> Any:
    """The dataset folder, each file it leaves out said on stderr (an RGB crop without depth)."""
    from oscl_core.extraction import open_folder

    folder = open_folder(path)
    for file, why in folder.skipped:
        print(f"oscl: skipped {file}: {why}", file=sys.stderr)
    return folder


def _cmd_experiment(args: argparse.Namespace) -> int:
    from oscl_core.datasets import load_dataset
    from oscl_core.experiment import ExperimentConfig, run_experiment
    from oscl_core.report import write_experiment

    tau_omega = args.tau if args.tau is not None else args.tau_omega
    tau_q = args.tau if args.tau is not None else args.tau_q
    config = ExperimentConfig(
        method=args.method,
        budget=args.budget,
        k=args.k,
        uncertainty=args.uncertainty,
        kernel=args.kernel,
        xi=args.xi,
        sigma=args.sigma,
        omega=args.omega,
        q=args.q,
        tau_omega=tau_omega,
        tau_q=tau_q,
        selection=args.selection,
        theta=args.theta,
        alpha=args.alpha,
        epsilon=args.epsilon,
        lp_graph=args.lp_graph,
        dtype=args.dtype,
        shuffle=args.shuffle,
        seed=args.seed,
        every=args.every,
        answer_delay=args.answer_delay,
        limit=args.limit,
    )
    data = load_dataset(_features_path(args, Path(args.out)), dtype=args.dtype)
    total = min(len(data), args.limit) if args.limit else len(data)
    bar, update = _progress(total, not args.quiet, args.method)
    with bar:
        result = run_experiment(data, config, progress=update)
    write_experiment(result, args.out, plots=not args.no_plots)
    s = result.summary
    print(
        f"{s['method']}: n={s['n']} classes={s['n_classes']} clusters={s['clusters']} "
        f"queries={s['queries']} ({s['query_fraction']:.1%}) accuracy={s['accuracy']:.4f} "
        f"V={s['v_measure']:.4f} (h={s['homogeneity']:.4f} c={s['completeness']:.4f}) "
        f"insert mean={s['insert_ms_mean']:.3f} ms p99={s['insert_ms_p99']:.3f} ms "
        f"→ {args.out}"
    )
    return 0


def _cmd_similarity(args: argparse.Namespace) -> int:
    from oscl_core.datasets import load_dataset
    from oscl_core.kernels import Cosine, Gaussian, InverseCityBlock, Kernel
    from oscl_core.similarity_analysis import similarity_analysis, write_similarity

    data = load_dataset(_features_path(args, Path(args.out)), dtype="float64")
    kernels: dict[str, Kernel] = {
        "icb": InverseCityBlock(xi=args.xi),
        "gaussian": Gaussian(sigma=args.sigma),
        "cosine": Cosine(),
    }
    reports = similarity_analysis(data, kernels, sample=args.sample, seed=args.seed)
    meta = {
        "data": str(args.data),
        "sample": min(args.sample, len(data)),
        "seed": args.seed,
        "xi": args.xi,
        "sigma": args.sigma,
    }
    write_similarity(reports, args.out, meta)
    print(f"{'kernel':<10} {'within-class best':>18} {'mean within':>12}")
    for r in reports:
        print(f"{r.kernel:<10} {r.fraction_self_best:>18.2%} {float(r.within.mean()):>12.6g}")
    print(f"→ {args.out}")
    return 0


def _dictionaries(args: argparse.Namespace) -> Any:
    """``--dictionaries``, or the default set cached in the settings' ``cache_dir``."""
    from app.services.dictionaries import load_dictionaries
    from app.settings import Settings

    def say(message: str) -> None:
        print(message, file=sys.stderr)

    return load_dictionaries(
        args.dictionaries, Settings().cache_dir, progress=None if args.quiet else say
    )


def _cmd_features(args: argparse.Namespace) -> int:
    from oscl_core.extraction import compute_features

    folder = _open_folder(args.data)
    dictionaries = _dictionaries(args)
    bar, update = _progress(len(folder), not args.quiet, f"features ({folder.kind})")
    with bar:
        compute_features(
            folder,
            dictionaries,
            args.out,
            workers=args.workers,
            resolution_deg=args.resolution,
            progress=update,
        )
    print(f"{len(folder)} {folder.kind} objects → {args.out}")
    return 0


def _cmd_learn_dictionaries(args: argparse.Namespace) -> int:
    from oscl_core.dictionaries import DEFAULT_SIZES, default_dictionaries, learn_hmp_dictionaries
    from oscl_core.features import prepare_lidar, prepare_rgbd

    say = None if args.quiet else lambda m: print(m, file=sys.stderr)
    if args.default_set:
        # How app/data/hmp-default.npz was made (with --compact): the seeded synthetic
        # scenes and the K-SVD settings of default_dictionaries, nothing else.
        if args.data or args.atoms:
            print("oscl: error: --default-set takes neither --data nor --atoms", file=sys.stderr)
            return 2
        d = default_dictionaries(seed=args.seed, progress=say)
        d.save(args.out, compact=args.compact)
        print(f"the default set (synthetic scenes, seed {args.seed}) → {args.out}")
        return 0
    if not args.data:
        print("oscl: error: give --data FOLDER (or --default-set)", file=sys.stderr)
        return 2
    folder = _open_folder(args.data)
    limit = args.max_objects or len(folder)

    def passes() -> Any:
        for k, obj in enumerate(folder.images()):
            if k >= limit:
                return
            if folder.kind == "rgbd":
                yield prepare_rgbd(obj.rgb, obj.depth, obj.loc)
            else:
                yield prepare_lidar(obj.points, resolution_deg=args.resolution)

    channels = ("gray", "rgb", "depth", "normal") if folder.kind == "rgbd" else ("depth", "normal")
    sizes = dict(DEFAULT_SIZES)
    if args.atoms:  # the 3-channel dictionaries get twice the atoms, as in the paper
        k1, k2 = args.atoms
        sizes = {c: (k1, k2) if c in ("gray", "depth") else (2 * k1, 2 * k2) for c in sizes}
    sizes = {c: sizes[c] for c in channels}
    d = learn_hmp_dictionaries(
        passes,
        sizes,
        patches_per_image=args.patches_per_image,
        layer2_per_image=args.layer2_per_image,
        n_iter=args.iterations,
        seed=args.seed,
        progress=say,
    )
    d.save(args.out, compact=args.compact)
    print(
        f"dictionaries for {', '.join(d.channels)} from {min(limit, len(folder))} "
        f"{folder.kind} objects → {args.out}"
    )
    return 0


def _add_dictionaries(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dictionaries",
        help="HMP dictionaries (.npz from learn-dictionaries) for a dataset folder; "
        "default: the generic set shipped with oscl",
    )


def _add_resolution(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--resolution",
        type=float,
        default=0.2,
        help="LiDAR range-image resolution in degrees (default: the paper's 0.2)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oscl",
        description="Semi-supervised online labelling of 3D object streams (online exemplar "
        "clustering, Tao/Triebel/Cremers IROS 2015).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "experiment",
        help="stream a labelled dataset through a method",
        description="Stream a dataset through a method and write summary.json, "
        "assignments.csv, curves.csv and the paper's plots into --out.",
    )
    p.add_argument(
        "--data",
        required=True,
        help=".npz with X (n × d) and y (n labels), or a dataset folder (its "
        "features are computed first, into OUT/features.npz)",
    )
    _add_dictionaries(p)
    _add_resolution(p)
    p.add_argument(
        "--method",
        choices=("active", "exemplar", "osc", "osc-lp"),  # oscl_core.experiment.METHODS
        default="active",
        help="active (the default learner), or the paper's exemplar, osc, osc-lp",
    )
    p.add_argument(
        "--budget",
        type=float,
        default=0.1,
        help="active: the share of the stream to ask about (0 < b <= 1)",
    )
    p.add_argument("--k", type=int, default=3, help="active: answers whose vote is the confidence")
    p.add_argument(
        "--uncertainty",
        type=float,
        default=0.0,
        help="active: share of the budget for objects between two labels (default 0)",
    )
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--seed", type=int, default=0, help="seed of --shuffle")
    p.add_argument("--shuffle", action="store_true", help="shuffle the stream (seeded)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument(
        "--every",
        type=int,
        default=0,
        help="checkpoint interval for curves.csv (0: 50 up to 5,000 objects, else 200)",
    )
    p.add_argument(
        "--answer-delay",
        type=int,
        default=0,
        help="the scripted supervisor answers a query this many insertions later",
    )
    p.add_argument("--limit", type=int, default=0, help="use only the first N objects")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_method_params(p)
    p.set_defaults(func=_cmd_experiment)

    p = sub.add_parser(
        "similarity",
        help="the paper's kernel analysis (Fig. 4)",
        description="Average within- vs between-class similarity per class for "
        "the ICB, Gaussian and cosine kernels on a seeded sample.",
    )
    p.add_argument(
        "--data",
        required=True,
        help=".npz with X (n × d) and y (n labels), or a dataset folder (its "
        "features are computed first, into OUT/features.npz)",
    )
    _add_dictionaries(p)
    _add_resolution(p)
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--sample", type=int, default=2000, help="number of sampled objects")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--xi", type=float, default=1e-6)
    p.add_argument("--sigma", type=float, default=1.0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_similarity)

    p = sub.add_parser(
        "features",
        help="HMP features of a dataset folder",
        description="Compute HMP features for a Washington RGB-D Object tree "
        "or a KITTI crop folder (index.csv) and write X, y, source to an .npz.",
    )
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="output .npz")
    _add_dictionaries(p)
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    _add_resolution(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_features)

    p = sub.add_parser(
        "learn-dictionaries",
        help="learn HMP dictionaries (K-SVD)",
        description="Learn layer-1 and layer-2 HMP dictionaries with K-SVD from "
        "a dataset folder (RGB-D: gray, RGB, depth, normals; KITTI: depth, normals), "
        "or the generic default set from seeded synthetic scenes (--default-set).",
    )
    p.add_argument("--data", help="dataset folder")
    p.add_argument(
        "--default-set",
        action="store_true",
        help="learn the default set the package ships (synthetic scenes; the 4 K-SVD "
        "iterations and sample sizes of oscl_core.dictionaries.default_dictionaries, "
        "--seed is its seed); with --compact this is app/data/hmp-default.npz",
    )
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument(
        "--compact",
        action="store_true",
        help="store the layer-2 atoms in 8 bits with a scale per atom (3.5 MiB instead of "
        "21.5 for the paper's sizes; features change by a cosine of about 0.99)",
    )
    p.add_argument("--iterations", type=int, default=10, help="K-SVD iterations per layer")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--patches-per-image", type=int, default=200, help="layer-1 patches sampled per object"
    )
    p.add_argument(
        "--layer2-per-image", type=int, default=50, help="layer-2 patches sampled per object"
    )
    p.add_argument("--max-objects", type=int, default=0, help="use at most N objects (0: all)")
    _add_resolution(p)
    p.add_argument(
        "--atoms",
        type=int,
        nargs=2,
        metavar=("K1", "K2"),
        help="layer-1 and layer-2 atoms of the 1-channel dictionaries (the 3-channel "
        "ones get twice as many); default 75 500 (the paper's)",
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_learn_dictionaries)
    _add_service_commands(sub)
    return parser


# ------------------------------------------------------------------ service
def _service_settings(args: argparse.Namespace, **extra: Any) -> Any:
    """Settings from the environment (``OSCL_*``), with the command line's --data-dir on top."""
    from app.settings import Settings

    overrides = dict(extra)
    if getattr(args, "data_dir", None):
        overrides["data_dir"] = Path(args.data_dir)
    return Settings(**overrides)


def _auth_service(args: argparse.Namespace) -> Any:
    from app.db.engine import make_engine, migrate
    from app.db.repository import Repository
    from app.services.auth import AuthService

    settings = _service_settings(args)
    engine = make_engine(settings.url, sqlite_synchronous=settings.sqlite_synchronous)
    migrate(engine)
    return AuthService(Repository(engine), settings)


def _listen(host: str, port: int) -> Any:
    """A socket bound to ``host:port`` (uvicorn listens on it), or None after one error line.

    Bound before anything is loaded: a busy port is said at once, not after the
    store is migrated and every stream's graph read.
    """
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        why = "is in use" if exc.errno == errno.EADDRINUSE else f"cannot be bound ({exc.strerror})"
        print(f"oscl: error: cannot serve: {host}:{port} {why}", file=sys.stderr)
        return None
    sock.set_inheritable(True)
    return sock


def _cmd_serve(args: argparse.Namespace) -> int:
    sock = _listen(args.host, args.port)  # first: before the slow imports and the store
    if sock is None:
        return 1
    import signal

    import uvicorn

    from app.main import create_app

    extra: dict[str, Any] = {}
    if args.dev:
        extra["dev"] = True
    settings = _service_settings(args, **extra)
    # A store that another oscl serve owns, or that cannot take writes (full, read-only,
    # unreachable), stops the start-up here with one line naming the cause, not with a
    # traceback from the lifespan. The ownership is held until the process exits.
    from app.db.engine import check_store
    from app.db.ownership import Ownership
    from app.errors import Unavailable

    ownership = Ownership(settings.url)
    try:
        ownership.acquire()
        check_store(settings.url, sqlite_synchronous=settings.sqlite_synchronous)
    except Unavailable as exc:
        ownership.release()
        sock.close()
        print(f"oscl: error: cannot serve: {exc}", file=sys.stderr)
        return 1
    app = create_app(settings, ownership)
    print(
        f"oscl serving on http://{args.host}:{args.port} (store: {settings.url})", file=sys.stderr
    )
    # One process: the clusterer of a stream has one writer (see app.services.writer),
    # and the store one owner (app.db.ownership).
    # A long keep-alive: a robot posting every few seconds keeps its connection, and the
    # race of a client reusing a connection the server is closing becomes rare.
    config = uvicorn.Config(
        app,
        host=args.host,
        port=args.port,
        log_level="warning",
        access_log=False,
        timeout_keep_alive=75,
        # Forwarded headers are believed only from OSCL_TRUSTED_PROXIES (app.main),
        # not from uvicorn's default of 127.0.0.1.
        proxy_headers=False,
    )

    class Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: Any) -> None:
            if not self.should_exit:  # a second Ctrl-C forces the exit, said by uvicorn
                name = signal.Signals(sig).name
                print(f"oscl: {name} received, shutting down", file=sys.stderr, flush=True)
            super().handle_exit(sig, frame)

        async def shutdown(self, sockets: list[Any] | None = None) -> None:
            await super().shutdown(sockets)
            # uvicorn then re-raises the signal: this process ends without unwinding.
            print("oscl: stopped", file=sys.stderr, flush=True)

    try:
        Server(config).run(sockets=[sock])
    finally:
        sock.close()
        ownership.release()
    return 0


def _cmd_users_add(args: argparse.Namespace) -> int:
    from app.errors import ServiceError

    if not args.password_stdin:
        print(
            "oscl: error: give the password on standard input with --password-stdin",
            file=sys.stderr,
        )
        return 2
    import re

    from app.api.schemas import NAME_PATTERN
    from oscl_core.exceptions import InvalidInputError

    if not re.fullmatch(NAME_PATTERN, args.name):
        print("oscl: error: a user name has only letters, digits and . _ @ -", file=sys.stderr)
        return 2
    password = sys.stdin.readline().rstrip("\r\n")
    try:
        user_id = _auth_service(args).add_user(args.name, args.role, password)
    except InvalidInputError as exc:  # the password policy (AuthService.add_user)
        print(f"oscl: error: {exc}", file=sys.stderr)
        return 2
    except ServiceError as exc:
        print(f"oscl: error: {exc}", file=sys.stderr)
        return 1
    print(f"user {args.name} ({args.role}) created with id {user_id}")
    return 0


def _cmd_users_list(args: argparse.Namespace) -> int:
    for u in _auth_service(args).repo.list_users():
        state = "disabled" if u["disabled"] else "active"
        print(f"{u['id']}\t{u['name']}\t{u['role']}\t{state}")
    return 0


def _cmd_users_set_disabled(args: argparse.Namespace) -> int:
    """``users disable NAME`` / ``users enable NAME`` (the last admin stays enabled)."""
    from app.errors import ServiceError

    disable = args.users_command == "disable"
    repo = _auth_service(args).repo
    user = repo.user_by_name(args.name)
    if user is None:
        print(f"oscl: error: no user {args.name!r}", file=sys.stderr)
        return 1
    try:
        repo.set_user_disabled(int(user["id"]), disable)
    except ServiceError as exc:
        print(f"oscl: error: {exc}", file=sys.stderr)
        return 1
    # A running server closes the account's open WebSockets at its next re-check.
    print(f"user {args.name} {'disabled (signed out everywhere)' if disable else 'enabled'}")
    return 0


def _cmd_keys_add(args: argparse.Namespace) -> int:
    key_id, key = _auth_service(args).add_key(args.name)
    print(f"robot key {args.name} created with id {key_id}; it is shown only now:", file=sys.stderr)
    print(key)
    return 0


def _cmd_keys_list(args: argparse.Namespace) -> int:
    for k in _auth_service(args).repo.list_keys():
        state = "revoked" if k["revoked_at"] else "active"
        print(f"{k['id']}\t{k['name']}\t{k['prefix']}…\t{state}")
    return 0


def _cmd_keys_revoke(args: argparse.Namespace) -> int:
    if not _auth_service(args).repo.revoke_key(args.id):
        print(f"oscl: error: no active key {args.id}", file=sys.stderr)
        return 1
    print(f"key {args.id} revoked")
    return 0


def _add_service_commands(sub: Any) -> None:
    from app.push import add_push_arguments, run_push

    def data_dir(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--data-dir",
            help="folder of the SQLite store (default ./oscl-data, or $OSCL_DATA_DIR; "
            "$OSCL_DATABASE_URL selects another database)",
        )

    p = sub.add_parser(
        "serve",
        help="run the labelling service",
        description="Run the labelling service (REST, WebSocket, OpenAPI at /docs). "
        "Settings come from OSCL_* environment variables (see the README).",
    )
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    data_dir(p)
    p.add_argument(
        "--dev",
        action="store_true",
        help="development mode: creates the admin dev/dev and the robot key oscl-dev-key",
    )
    p.set_defaults(func=_cmd_serve)

    from app.worker import add_worker_arguments, run_worker

    p = sub.add_parser(
        "worker",
        help="compute HMP features for servers with OSCL_BROKER_URL (RabbitMQ)",
        description="Take feature-extraction jobs from the broker's durable queue, one at "
        "a time, and answer each job's server (see the README's worker pool).",
    )
    add_worker_arguments(p)
    p.set_defaults(func=run_worker)

    p = sub.add_parser("push", help="stream a dataset folder to a running server")
    add_push_arguments(p)
    p.set_defaults(func=run_push)

    from app.transfer import add_transfer_commands

    add_transfer_commands(sub)

    users = sub.add_parser("users", help="supervisor accounts").add_subparsers(
        dest="users_command", required=True, metavar="ACTION"
    )
    p = users.add_parser("add", help="create an account")
    p.add_argument("name")
    p.add_argument("--role", choices=("admin", "supervisor"), default="supervisor")
    p.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    data_dir(p)
    p.set_defaults(func=_cmd_users_add)
    p = users.add_parser("list", help="list accounts")
    data_dir(p)
    p.set_defaults(func=_cmd_users_list)
    for action, what in (
        ("disable", "disable an account and sign it out everywhere"),
        ("enable", "enable a disabled account again"),
    ):
        p = users.add_parser(action, help=what)
        p.add_argument("name")
        data_dir(p)
        p.set_defaults(func=_cmd_users_set_disabled)

    keys = sub.add_parser("keys", help="robot API keys").add_subparsers(
        dest="keys_command", required=True, metavar="ACTION"
    )
    p = keys.add_parser("add", help="create a robot key (printed once)")
    p.add_argument("name")
    data_dir(p)
    p.set_defaults(func=_cmd_keys_add)
    p = keys.add_parser("list", help="list robot keys")
    data_dir(p)
    p.set_defaults(func=_cmd_keys_list)
    p = keys.add_parser("revoke", help="revoke a robot key")
    p.add_argument("id", type=int)
    data_dir(p)
    p.set_defaults(func=_cmd_keys_revoke)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("oscl")
    except PackageNotFoundError:  # a source tree that was never installed
        return "unknown (not installed)"


def _own_parsers(parser: argparse.ArgumentParser) -> None:
    """Each command's parser records itself, so that its own usage reports what it refuses."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                sub.set_defaults(_parser=sub)
                _own_parsers(sub)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    parser.add_argument("--version", action="version", version=f"oscl {_version()}")
    _own_parsers(parser)
    # argparse reports an unknown option of a command with the top-level usage
    # ("oscl serve --prot" → "usage: oscl [-h] COMMAND ..."); the command's is the useful one.
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        getattr(args, "_parser", parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    try:
        return int(args.func(args))
    except OsclError as exc:
        print(f"oscl: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
