"""Checks what a schema cannot: that the Kubernetes manifests in deploy/k8s hang together.

Every Deployment's selector matches its pod labels and a Service selects it; every container
requests CPU and memory and sets a memory limit; a container with ports has readiness and
liveness probes on one of them; workers get a grace period long enough to checkpoint; the
kustomization lists every manifest. Usage: python scripts/check_manifests.py deploy/k8s
"""

import pathlib
import sys

import yaml


def main(root: pathlib.Path) -> list[str]:
    problems = []
    kustomization = yaml.safe_load((root / "kustomization.yaml").read_text())
    files = sorted(p.name for p in root.glob("*.yaml") if p.name != "kustomization.yaml")
    if sorted(kustomization.get("resources", [])) != files:
        problems.append(f"kustomization resources {kustomization.get('resources')} != {files}")
    docs = [d for f in files for d in yaml.safe_load_all((root / f).read_text()) if d]
    services = [d for d in docs if d["kind"] == "Service"]
    deployments = [d for d in docs if d["kind"] == "Deployment"]
    if {d["kind"] for d in docs} - {"Deployment", "Service"}:
        problems.append(f"unexpected kinds: {sorted({d['kind'] for d in docs})}")
    for d in deployments:
        name = d["metadata"]["name"]
        selector = d["spec"]["selector"]["matchLabels"]
        labels = d["spec"]["template"]["metadata"]["labels"]
        if not selector or any(labels.get(k) != v for k, v in selector.items()):
            problems.append(f"{name}: selector {selector} does not match pod labels {labels}")
        pod = d["spec"]["template"]["spec"]
        for c in pod["containers"]:
            resources = c.get("resources", {})
            requests = resources.get("requests", {})
            if not {"cpu", "memory"} <= requests.keys():
                problems.append(f"{name}/{c['name']}: requests {requests} lack cpu or memory")
            if "memory" not in resources.get("limits", {}):
                problems.append(f"{name}/{c['name']}: no memory limit")
            ports = {p.get("name") for p in c.get("ports", [])}
            for probe in ("readinessProbe", "livenessProbe") if ports else ():
                port = c.get(probe, {}).get("httpGet", {}).get("port")
                if port not in ports:
                    problems.append(f"{name}/{c['name']}: {probe} not on a declared port")
        if name.endswith("worker") and pod.get("terminationGracePeriodSeconds", 30) < 120:
            problems.append(f"{name}: a grace period under 120 s leaves no time to checkpoint")
        if any(c.get("ports") for c in pod["containers"]) and not any(
            all(labels.get(k) == v for k, v in s["spec"]["selector"].items()) for s in services
        ):
            problems.append(f"{name}: serves ports but no Service selects it")
    return problems


if __name__ == "__main__":
    found = main(pathlib.Path(sys.argv[1]))
    for problem in found:
        print(problem)
    sys.exit(1 if found else 0)
