"""deploy/: the Kubernetes manifests render and validate against the Kubernetes schemas offline,
and every container command line in Compose and Kubernetes is one our CLI accepts, with ports,
probes and addresses that agree. (No container runtime here: nothing is built or run.)"""

import pathlib
import shutil
import subprocess

import kubernetes_validate
import pytest
import yaml
from replay_helpers import require

from flappy_dist.cli import build_parser

ROOT = pathlib.Path(__file__).resolve().parent.parent
MOUNT = "/etc/flappy-dist-secrets/"  # where the pods mount the Secret
KUBERNETES = "1.32.0"  # the schemas of the kubectl on these machines


@pytest.fixture
def kubectl():
    require(shutil.which("kubectl") is not None, "kubectl (a Kubernetes release's binary)")


def render(path: str) -> list[dict]:
    shown = subprocess.run(
        ["kubectl", "kustomize", str(ROOT / path)],  # no flag: as `kubectl apply -k` reads it
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert shown.returncode == 0, shown.stderr
    return [doc for doc in yaml.safe_load_all(shown.stdout) if doc]


def flappy_args(command: list[str]) -> list[str]:
    """The flappy-dist arguments of a container command line, checked by our parser."""
    assert command[0] == "flappy-dist", command
    args = command[1:]
    build_parser().parse_args(args)  # exits (a test failure) on a flag that does not exist
    return args


def flag(args: list[str], name: str) -> str | None:
    for i, arg in enumerate(args):
        if arg == name:
            return args[i + 1]
        if arg.startswith(name + "="):
            return arg.split("=", 1)[1]
    return None


def containers(docs: list[dict]) -> dict[str, dict]:
    found = {}
    for doc in docs:
        if doc["kind"] in ("Deployment", "StatefulSet"):
            for container in doc["spec"]["template"]["spec"]["containers"]:
                found[doc["metadata"]["name"]] = container
    return found


def test_the_configmaps_files_are_the_repositorys_configs():
    """deploy/k8s/base/configs/ (inside the kustomization, for plain `kubectl apply -k`) holds
    what configs/ does: after changing a config, `make k8s-configs`."""
    copies = sorted(p.name for p in (ROOT / "deploy/k8s/base/configs").iterdir())
    assert copies == ["cpu.yaml", "gpu.yaml", "paper.yaml"]
    for name in copies:
        copy = (ROOT / "deploy/k8s/base/configs" / name).read_text()
        assert copy == (ROOT / "configs" / name).read_text(), f"{name}: run make k8s-configs"


@pytest.mark.usefixtures("kubectl")
@pytest.mark.parametrize("path", ["deploy/k8s", "deploy/k8s/overlays/gpu"])
def test_kubernetes_manifests_render_and_validate(path):
    docs = render(path)
    kinds = sorted((d["kind"], d["metadata"]["name"].rsplit("-", 1)[0]) for d in docs)
    assert ("StatefulSet", "flappy-dist") in kinds and ("Service", "flappy-dist") in kinds
    for doc in docs:
        kubernetes_validate.validate(doc, KUBERNETES, strict=True)
    learner = containers(docs)["flappy-dist-learner"]
    if path.endswith("gpu"):
        assert learner["resources"]["limits"] == {"nvidia.com/gpu": 1}
        assert flag(flappy_args(learner["command"]), "--device") == "cuda"
        assert learner["image"].endswith(":cuda")
    else:
        assert "limits" not in learner["resources"]


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> set[str]:
    """The files `make deploy-secrets` writes: what the Secret and Compose hold."""
    folder = tmp_path_factory.mktemp("secrets")
    made = subprocess.run(
        ["make", "--no-print-directory", "-s", "deploy-secrets", f"SECRETS={folder}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert made.returncode == 0, made.stdout + made.stderr
    names = {p.name for p in folder.iterdir()}
    assert {"ca.pem", "server.pem", "server.key", "auth.yaml", "actor.token"} <= names
    assert "ca.key" not in names  # the CA's key is never handed out
    return names


def secret_files(args: list[str], mount: str) -> set[str]:
    return {a.split("=", 1)[1][len(mount) :] for a in args if "=" + mount in a}


@pytest.mark.usefixtures("kubectl")
def test_kubernetes_commands_ports_probes_and_configs_agree(secrets):
    docs = render("deploy/k8s")
    (service,) = [d for d in docs if d["kind"] == "Service"]
    (config_map,) = [d for d in docs if d["kind"] == "ConfigMap"]
    pods = containers(docs)
    server = pods["flappy-dist-server"]
    args = flappy_args(server["command"])
    ports = {p["name"]: p["containerPort"] for p in server["ports"]}
    assert ports == {
        "grpc": int(flag(args, "--port")),
        "control": int(flag(args, "--control-port")),
        "metrics": int(flag(args, "--metrics-port")),
    }
    for probe in (server["readinessProbe"], server["livenessProbe"]):
        check = flappy_args(probe["exec"]["command"])
        assert check[0] == "health" and flag(check, "--server") == f"localhost:{ports['control']}"
        assert secret_files(check, MOUNT) <= secrets
    served = {p["name"]: (p["port"], p["targetPort"]) for p in service["spec"]["ports"]}
    assert served == {name: (port, name) for name, port in ports.items()}  # the clients reach each
    address = f"{service['metadata']['name']}:{served['grpc'][0]}"
    for name, container in pods.items():
        args = flappy_args(container["command"])
        config = flag(args, "--config")
        assert (
            config.startswith("/etc/flappy-dist/")
            and config.rsplit("/", 1)[1] in config_map["data"]
        )
        assert secret_files(args, MOUNT) <= secrets, name
        if name != "flappy-dist-server":
            assert flag(args, "--server") == address, name
            assert flag(args, "--tls-ca") == MOUNT + "ca.pem"
            assert (
                flag(args, "--token-file")
                == MOUNT + ("learner" if "learner" in name else "actor") + ".token"
            )
        else:
            assert flag(args, "--auth-file") == MOUNT + "auth.yaml" and flag(args, "--tls-cert")
    assert set(config_map["data"]) == {"cpu.yaml", "paper.yaml", "gpu.yaml"}
    assert config_map["data"]["cpu.yaml"] == (ROOT / "configs/cpu.yaml").read_text()


def test_compose_commands_ports_and_health_check_agree(secrets):
    compose = yaml.safe_load((ROOT / "deploy/compose.yaml").read_text())
    services = compose["services"]
    server = flappy_args(["flappy-dist", *services["server"]["command"]])
    port, metrics = flag(server, "--port"), flag(server, "--metrics-port")
    control = flag(server, "--control-port")
    published = [f"{p}:{p}" for p in (port, control, metrics)]
    assert services["server"]["ports"] == published
    check = services["server"]["healthcheck"]["test"]
    assert check[0] == "CMD" and flag(flappy_args(check[1:]), "--server") == f"localhost:{control}"
    assert set(compose["secrets"]) <= secrets
    for name, secret in compose["secrets"].items():
        assert secret["file"] == f"secrets/{name}"  # deploy/secrets, made by make deploy-secrets
    for role, service in services.items():
        given = secret_files(service.get("command", []), "/run/secrets/")
        given |= secret_files(service.get("healthcheck", {}).get("test", []), "/run/secrets/")
        assert given <= set(service.get("secrets", [])), role
    for role in ("learner", "actor"):
        args = flappy_args(["flappy-dist", *services[role]["command"]])
        assert flag(args, "--server") == f"server:{port}", role
        assert (ROOT / flag(args, "--config")).is_file()  # in the image at /app/configs
        assert services[role]["depends_on"]["server"]["condition"] == "service_healthy"
        assert flag(args, "--token-file") == f"/run/secrets/{role}.token"
    assert flag(server, "--checkpoint-dir") == "/data/checkpoints"
    assert "checkpoints:/data/checkpoints" in services["server"]["volumes"]
    assert compose["x-flappy"]["build"]["dockerfile"] == "deploy/Dockerfile"
    assert (ROOT / "deploy/Dockerfile").is_file()


def test_makefile_deploy_targets_reach_their_commands():
    def dry(*args: str) -> str:
        return subprocess.run(
            ["make", "--no-print-directory", "-n", *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        ).stdout

    assert "kubectl scale deployment/flappy-dist-actor --replicas=64" in dry(
        "k8s-scale", "ACTORS=64"
    )
    assert "deploy/compose.yaml up --build --detach --scale actor=8" in dry(
        "compose-up", "ACTORS=8"
    )
    assert dry("k8s-render", "OVERLAY=gpu").strip().endswith("deploy/k8s/overlays/gpu")
    assert dry("k8s-eval").strip() == "kubectl apply -k deploy/k8s/eval"


@pytest.mark.usefixtures("kubectl")
def test_the_eval_job_plays_every_shard_of_one_evaluation_once():
    (job,) = render("deploy/k8s/eval")
    kubernetes_validate.validate(job, KUBERNETES, strict=True)
    spec = job["spec"]
    assert spec["completionMode"] == "Indexed" and spec["parallelism"] <= spec["completions"]
    (container,) = spec["template"]["spec"]["containers"]
    index = "$(JOB_COMPLETION_INDEX)"
    (env,) = [e for e in container["env"] if e["name"] == "JOB_COMPLETION_INDEX"]
    assert "job-completion-index" in env["valueFrom"]["fieldRef"]["fieldPath"]
    shard = flag(container["command"], "--shard")
    assert shard == f"{index}/{spec['completions']}"  # pod K plays part K of completions parts
    for k in (0, spec["completions"] - 1):  # what the pods run, once the index is filled in
        args = flappy_args([a.replace(index, str(k)) for a in container["command"]])
        assert args[0] == "eval" and "--json" in args  # the pod's log is its shard's result
    assert int(flag(args, "--episodes")) % spec["completions"] == 0
    assert flag(args, "--score-limit") == "none" and flag(args, "--checkpoint").startswith("paper:")
    assert "'.[train,paper,plot]'" in (ROOT / "deploy/Dockerfile").read_text()  # paper:NAME there
