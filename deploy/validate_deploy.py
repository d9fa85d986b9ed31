"""Offline checks of Tandem's deployment files (called by deploy/validate.sh).

    python validate_deploy.py k8s DIR              manifests + kustomization in DIR
    python validate_deploy.py k8s-rendered FILE    `kubectl kustomize` output
    python validate_deploy.py compose FILE         compose semantics (the schema
                                                   check is check-jsonschema's)
    python validate_deploy.py argv-log FILE        command lines recorded by a
                                                   dry run of the Slurm script

Kubernetes objects are validated strictly (unknown fields fail) against the
JSON schemas that kubernetes-validate bundles, for the oldest and newest
Kubernetes versions in K8S_VERSIONS; a kind without a schema is an error,
not a warning. On top of the schemas: duplicate YAML keys, references
between objects (selectors, envFrom, $(VAR), probe ports, the workers'
coordinator URL), the kustomization's file list, and the flags passed to
`tandem` and `tandem-worker` against their command-line interface.

Prints one line per checked file ("ok FILE: ...") and exits 1 on any error.
"""

from __future__ import annotations

import functools
import re
import sys
from pathlib import Path
from urllib.parse import urlparse

import kubernetes_validate
import kubernetes_validate.utils
import yaml

# kubernetes-validate parses the (large) schema files on every call: once is
# enough here.
kubernetes_validate.utils.schema_contents = functools.lru_cache(maxsize=None)(
    kubernetes_validate.utils.schema_contents)

K8S_VERSIONS = ("1.30.0", "1.37.0")

# The binaries' flags (keep in step with coordinator/cli/src/cli.rs and the
# worker's CLI). Values: None = takes no value.
TRAIN_FLAGS = {
    "--preset": "value", "--config": "value", "--job": "value", "--store": "value",
    "--workers": "value", "--listen": "value", "--threads": "value",
    "--resume": None, "--resume-if-exists": None, "--log-json": None, "--quiet": None, "--log-lines": None,
    "--tls-cert": "value", "--tls-key": "value",
    "--lease-tasks": "value", "--heartbeat-ms": "value", "--worker-timeout-ms": "value",
    "--lease-ttl-ms": "value", "--lease-max-s": "value", "--max-attempts": "value",
    "--checkpoint-ms": "value", "--baseline": "value",
}
WORKER_FLAGS = {
    "--coordinator": "value", "--threads": "value", "--store": "value", "--name": "value",
    "--log-json": None, "--ca-cert": "value", "--max-tasks": "value",
    "--give-up-after": "value",
}
# What a worker's S3 client needs from its environment when the coordinator
# names an s3:// store (a worker opens the store URL the coordinator names).
S3_ENV = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_REGION")
PRESETS = {"quick", "paper", "tiny"}
KUSTOMIZATION_KEYS = {
    "apiVersion", "kind", "resources", "images", "namespace", "labels", "commonLabels",
    "commonAnnotations", "namePrefix", "nameSuffix", "configMapGenerator",
    "secretGenerator", "generatorOptions", "patches", "replicas", "components",
}

errors: list[str] = []


def error(where: str, msg: str) -> None:
    errors.append(f"{where}: {msg}")


class StrictLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate mapping keys (PyYAML keeps the last)."""

    def construct_mapping(self, node, deep=False):
        self.flatten_mapping(node)  # resolves `<<` merge keys first
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep)


def load_docs(path: Path) -> list:
    try:
        return [d for d in yaml.load_all(path.read_text(), Loader=StrictLoader) if d is not None]
    except (OSError, yaml.YAMLError) as e:
        error(str(path), f"not valid YAML: {e}")
        return []


# ---------------------------------------------------------------- command lines

def is_tandem(arg0) -> str | None:
    """`tandem` or `tandem-worker` when arg0 runs one of them (bare or a path)."""
    m = re.fullmatch(r"(?:\S*/)?(tandem|tandem-worker)", str(arg0))
    return m.group(1) if m else None


def check_cli(where: str, argv: list[str]) -> None:
    """argv: the full command line (binary name first, may be a path)."""
    if not argv:
        error(where, "empty command")
        return
    binary = Path(str(argv[0])).name
    args = [str(a) for a in argv[1:]]
    if binary == "tandem":
        if not args or args[0] != "train":
            error(where, f"expected `tandem train ...`, got {argv!r}")
            return
        flags, required = TRAIN_FLAGS, ("--job", "--store", "--workers", "--listen", "--resume-if-exists")
        args = args[1:]
    elif binary == "tandem-worker":
        flags, required = WORKER_FLAGS, ("--coordinator", "--threads")
    else:
        error(where, f"unknown binary {binary!r}")
        return
    seen: dict[str, str | None] = {}
    i = 0
    while i < len(args):
        a = args[i]
        if a not in flags:
            error(where, f"{binary}: unknown argument {a!r}")
            i += 1
            continue
        if flags[a] is None:
            seen[a] = None
            i += 1
        else:
            if i + 1 >= len(args) or args[i + 1].startswith("--"):
                error(where, f"{binary}: {a} needs a value")
                i += 1
                continue
            seen[a] = args[i + 1]
            i += 2
    for r in required:
        if r not in seen:
            error(where, f"{binary}: missing {r}")
    is_var = lambda v: v is not None and (v.startswith("$(") or v.startswith("$"))  # noqa: E731
    if binary == "tandem":
        if ("--preset" in seen) == ("--config" in seen):
            error(where, "tandem train: exactly one of --preset, --config")
        p = seen.get("--preset")
        if p is not None and not is_var(p) and p not in PRESETS:
            error(where, f"tandem train: unknown preset {p!r}")
        if seen.get("--workers") != "0":
            error(where, "tandem train: a cluster coordinator needs --workers 0")
        listen = seen.get("--listen") or ""
        if not is_var(listen) and not re.fullmatch(r"0\.0\.0\.0:\d+", listen):
            error(where, f"tandem train: --listen {listen!r} should be 0.0.0.0:PORT")
        store = seen.get("--store") or ""
        if not is_var(store) and not re.match(r"(s3://[^/]+|file:///|memory://)", store):
            error(where, f"tandem train: --store {store!r} is not s3://, file:/// or memory://")
        if ("--tls-cert" in seen) != ("--tls-key" in seen):
            error(where, "tandem train: --tls-cert and --tls-key go together")
    else:
        t = seen.get("--threads")
        if t is not None and not is_var(t) and not (t.isdigit() and int(t) > 0):
            error(where, f"tandem-worker: --threads {t!r} is not a positive integer")
        url = seen.get("--coordinator") or ""
        if not is_var(url) and not re.fullmatch(r"https?://[A-Za-z0-9.-]+:\d+", url):
            error(where, f"tandem-worker: --coordinator {url!r} should be http(s)://HOST:PORT")


# ---------------------------------------------------------------- Kubernetes

def pod_spec(obj: dict) -> dict | None:
    if obj.get("kind") in ("Deployment", "Job", "StatefulSet", "DaemonSet"):
        return obj.get("spec", {}).get("template", {}).get("spec")
    return None


def pod_labels(obj: dict) -> dict:
    return obj.get("spec", {}).get("template", {}).get("metadata", {}).get("labels", {}) or {}


def check_k8s_objects(objs: list[tuple[str, dict]]) -> None:
    """objs: (file, object). Schema per object, then references between them."""
    for where, obj in objs:
        if not isinstance(obj, dict) or "kind" not in obj or "apiVersion" not in obj:
            error(where, "not a Kubernetes object (no kind/apiVersion)")
            continue
        name = f"{where} {obj['kind']}/{obj.get('metadata', {}).get('name', '?')}"
        for version in K8S_VERSIONS:
            try:
                kubernetes_validate.validate(obj, version, strict=True)
            except kubernetes_validate.ValidationError as e:
                path = ".".join(str(p) for p in e.path)
                error(name, f"k8s {version}: {path}: {e.message}")
            except kubernetes_validate.SchemaNotFoundError as e:
                error(name, f"k8s {version}: {e.message}")

    by_kind: dict[str, dict[str, dict]] = {}
    for _, obj in objs:
        if isinstance(obj, dict) and "kind" in obj:
            by_kind.setdefault(obj["kind"], {})[obj.get("metadata", {}).get("name")] = obj
    configmaps = by_kind.get("ConfigMap", {})
    secrets = by_kind.get("Secret", {})
    services = by_kind.get("Service", {})
    workloads = [(w, o) for w, o in objs if isinstance(o, dict) and pod_spec(o) is not None]
    store_env: dict[str, list[tuple[str, set]]] = {"tandem": [], "tandem-worker": []}

    for where, obj in workloads:
        name = f"{where} {obj['kind']}/{obj['metadata']['name']}"
        labels = pod_labels(obj)
        spec = pod_spec(obj) or {}
        sel = obj["spec"].get("selector", {}).get("matchLabels")
        if obj["kind"] != "Job" and sel is not None:
            if any(labels.get(k) != v for k, v in sel.items()):
                error(name, f"selector {sel} does not match the pod labels {labels}")
        restart = spec.get("restartPolicy", "Always")
        if obj["kind"] == "Job" and restart not in ("OnFailure", "Never"):
            error(name, f"a Job needs restartPolicy OnFailure or Never, not {restart}")
        if obj["kind"] == "Deployment" and restart != "Always":
            error(name, f"a Deployment needs restartPolicy Always, not {restart}")
        if not (spec.get("securityContext", {}) or {}).get("runAsNonRoot"):
            error(name, "pod securityContext.runAsNonRoot is not true")
        for c in spec.get("containers", []):
            cname = f"{name} container {c.get('name')}"
            env_names = {e["name"] for e in c.get("env", [])}
            for src in c.get("envFrom", []):
                for key, pool in (("configMapRef", configmaps), ("secretRef", secrets)):
                    ref = src.get(key)
                    if ref is None:
                        continue
                    target = pool.get(ref.get("name"))
                    if target is None:
                        if not ref.get("optional"):
                            error(cname, f"envFrom {key} {ref.get('name')!r} is not defined here")
                        continue
                    env_names |= set((target.get("data") or {}).keys())
                    env_names |= set((target.get("stringData") or {}).keys())
            argv = list(c.get("command", [])) + list(c.get("args", []))
            for a in argv:
                for var in re.findall(r"\$\(([A-Za-z_][A-Za-z0-9_]*)\)", str(a)):
                    if var not in env_names:
                        error(cname, f"$({var}) is not set by env or envFrom")
            if argv and is_tandem(argv[0]):
                check_cli(cname, argv)
                if "TANDEM_TOKEN" not in env_names:
                    error(cname, "TANDEM_TOKEN is not set by env or envFrom")
                if is_tandem(argv[0]) == "tandem" or "--store" not in argv:
                    store_env[is_tandem(argv[0])].append((cname, env_names))
            elif argv:
                error(cname, f"runs {argv[0]!r}, not tandem or tandem-worker")
            port_names = {p.get("name") for p in c.get("ports", []) if p.get("name")}
            port_nums = {p.get("containerPort") for p in c.get("ports", [])}
            for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
                port = ((c.get(probe) or {}).get("tcpSocket") or {}).get("port")
                if port is not None and port not in port_names | port_nums:
                    error(cname, f"{probe} port {port!r} is not a container port")
            cpu = ((c.get("resources") or {}).get("limits") or {}).get("cpu")
            for e in c.get("env", []):
                rf = (e.get("valueFrom") or {}).get("resourceFieldRef")
                if rf and rf.get("resource") == "limits.cpu" and cpu is None:
                    error(cname, f"env {e['name']} reads limits.cpu, which is not set")
            # The workers' coordinator URL names a Service and its port.
            if argv and is_tandem(argv[0]) == "tandem-worker" and "--coordinator" in argv:
                url = urlparse(str(argv[argv.index("--coordinator") + 1]))
                host = (url.hostname or "").split(".")[0]
                svc = services.get(host)
                if svc is None:
                    error(cname, f"--coordinator host {url.hostname!r} is no Service here")
                elif url.port not in {p.get("port") for p in svc["spec"].get("ports", [])}:
                    error(cname, f"--coordinator port {url.port} is not a port of Service {host}")

    check_worker_store_env(store_env)

    for name, svc in services.items():
        sel = svc.get("spec", {}).get("selector") or {}
        matches = [o for _, o in workloads if all(pod_labels(o).get(k) == v for k, v in sel.items())]
        if len(matches) != 1:
            error(f"Service/{name}", f"selector {sel} matches {len(matches)} workloads, expected 1")
            continue
        containers = (pod_spec(matches[0]) or {}).get("containers", [])
        names = {p.get("name") for c in containers for p in c.get("ports", [])}
        nums = {p.get("containerPort") for c in containers for p in c.get("ports", [])}
        for p in svc["spec"].get("ports", []):
            if p.get("targetPort", p.get("port")) not in names | nums:
                error(f"Service/{name}", f"targetPort {p.get('targetPort')!r} is no container port")


def check_worker_store_env(store_env: dict[str, list[tuple[str, object]]]) -> None:
    """A worker opens the store the coordinator names: it needs the AWS_*
    settings the coordinator has (names for Kubernetes, name=value for
    compose), unless it is given its own --store."""
    for cname, cenv in store_env["tandem"]:
        needed = {k for k in cenv if k.startswith("AWS_")}
        for wname, wenv in store_env["tandem-worker"]:
            for k in sorted(needed):
                if k not in wenv:
                    error(wname, f"no {k}, which the coordinator ({cname}) has for its store")
                elif isinstance(cenv, dict) and isinstance(wenv, dict) and cenv[k] != wenv[k]:
                    error(wname, f"{k}={wenv[k]!r}, the coordinator has {cenv[k]!r}")


def check_k8s_dir(d: Path) -> None:
    kpath = d / "kustomization.yaml"
    docs = load_docs(kpath)
    resources: list[str] = []
    if len(docs) != 1 or not isinstance(docs[0], dict):
        error(str(kpath), "expected one YAML mapping")
        k = {}
    else:
        k = docs[0]
    if k:
        if k.get("apiVersion") != "kustomize.config.k8s.io/v1beta1" or k.get("kind") != "Kustomization":
            error(str(kpath), "apiVersion/kind must be kustomize.config.k8s.io/v1beta1 Kustomization")
        for key in set(k) - KUSTOMIZATION_KEYS:
            error(str(kpath), f"unknown key {key!r}")
        resources = k.get("resources") or []
        if not isinstance(resources, list) or not resources:
            error(str(kpath), "resources must be a non-empty list")
            resources = []
        for r in resources:
            if not (d / str(r)).is_file():
                error(str(kpath), f"resource {r!r} is not a file in {d}")
        if len(set(resources)) != len(resources):
            error(str(kpath), "a resource is listed twice")
        for f in sorted(d.glob("*.yaml")):
            if f.name != "kustomization.yaml" and f.name not in resources:
                error(str(kpath), f"{f.name} is not listed in resources")
        if not errors:
            print(f"ok {kpath}: Kustomization, {len(resources)} resources")

    objs: list[tuple[str, dict]] = []
    for r in resources:
        f = d / str(r)
        if f.is_file():
            for obj in load_docs(f):
                objs.append((str(f), obj))
    n_err = len(errors)
    check_k8s_objects(objs)
    images = {c.get("image") for _, o in objs for c in (pod_spec(o) or {}).get("containers", [])}
    for img in (k.get("images") or []) if k else []:
        if img.get("name") not in images:
            error(str(kpath), f"images entry {img.get('name')!r} matches no container image")
    if len(errors) == n_err:
        for r in resources:
            kinds = [o.get("kind") for w, o in objs if w == str(d / str(r))]
            print(f"ok {d / str(r)}: {', '.join(kinds)} (strict, k8s {' and '.join(K8S_VERSIONS)})")


def check_k8s_rendered(f: Path) -> None:
    objs = [(str(f), o) for o in load_docs(f)]
    n_err = len(errors)
    check_k8s_objects(objs)
    if len(errors) == n_err:
        print(f"ok {f}: {len(objs)} rendered objects (strict, k8s {' and '.join(K8S_VERSIONS)})")


# ---------------------------------------------------------------- compose

def check_compose(f: Path) -> None:
    docs = load_docs(f)
    if len(docs) != 1 or not isinstance(docs[0], dict):
        error(str(f), "expected one YAML mapping")
        return
    c = docs[0]
    services = c.get("services") or {}
    volumes = set((c.get("volumes") or {}).keys())
    store_env: dict[str, list[tuple[str, dict]]] = {"tandem": [], "tandem-worker": []}
    for name, s in services.items():
        where = f"{f} service {name}"
        if "image" not in s and "build" not in s:
            error(where, "neither image nor build")
        dep = s.get("depends_on") or {}
        for target, cond in (dep.items() if isinstance(dep, dict) else ((t, {}) for t in dep)):
            if target not in services:
                error(where, f"depends_on {target!r} is not a service")
            condition = (cond or {}).get("condition", "service_started")
            if condition == "service_healthy" and "healthcheck" not in services.get(target, {}):
                error(where, f"depends_on {target} service_healthy, but {target} has no healthcheck")
        for v in s.get("volumes") or []:
            src = (v.split(":", 1)[0] if isinstance(v, str) else v.get("source", ""))
            if src and not src.startswith((".", "/", "~", "$")) and src not in volumes:
                error(where, f"volume {src!r} is not declared under top-level volumes")
        cmd = s.get("command")
        if isinstance(cmd, list) and cmd and is_tandem(cmd[0]):
            check_cli(where, cmd)
            env = s.get("environment") or {}
            if isinstance(env, list):
                env = dict(str(e).split("=", 1) if "=" in str(e) else (str(e), None) for e in env)
            if "TANDEM_TOKEN" not in env:
                error(where, "no TANDEM_TOKEN in environment")
            if is_tandem(cmd[0]) == "tandem" or "--store" not in cmd:
                store_env[is_tandem(cmd[0])].append((where, env))
        replicas = (s.get("deploy") or {}).get("replicas")
        if replicas is not None:
            # A scaled service: no fixed name, no fixed host port.
            if "container_name" in s:
                error(where, "container_name prevents --scale")
            for p in s.get("ports") or []:
                if ":" in str(p):
                    error(where, f"host port {p!r} prevents --scale")
            cpus = (((s.get("deploy") or {}).get("resources") or {}).get("limits") or {}).get("cpus")
            if cpus is not None and isinstance(cmd, list) and "--threads" in cmd:
                threads = str(cmd[cmd.index("--threads") + 1])
                if threads.isdigit() and float(cpus) != float(threads):
                    error(where, f"--threads {threads} but cpus limit {cpus}")
    check_worker_store_env(store_env)
    if not errors:
        print(f"ok {f}: {len(services)} services (semantics; schema by check-jsonschema)")


def check_argv_log(f: Path) -> None:
    """The command lines that the fake binaries recorded in a dry run of the
    Slurm script (one JSON object a line: argv, token)."""
    import json

    runs = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
    binaries = sorted({is_tandem(r["argv"][0]) or r["argv"][0] for r in runs})
    if binaries != ["tandem", "tandem-worker"]:
        error(str(f), f"expected runs of tandem and tandem-worker, got {binaries}")
    for r in runs:
        check_cli(f"{f} {' '.join(r['argv'])}", r["argv"])
    tokens = {r.get("token") for r in runs}
    if len(tokens) != 1 or not re.fullmatch(r"[0-9a-f]{64}", tokens.pop() or ""):
        error(str(f), "every process needs the same 64-hex-digit TANDEM_TOKEN")
    if not errors:
        print(f"ok {f}: {len(runs)} processes, flags and token as expected")


def main(argv: list[str]) -> int:
    commands = {"k8s": check_k8s_dir, "k8s-rendered": check_k8s_rendered,
                "compose": check_compose, "argv-log": check_argv_log}
    if len(argv) != 3 or argv[1] not in commands:
        print(__doc__, file=sys.stderr)
        return 2
    what, path = argv[1], Path(argv[2])
    commands[what](path)
    for e in errors:
        print(f"ERROR {e}", file=sys.stderr)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
