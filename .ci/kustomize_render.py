#!/usr/bin/env python3
"""Render a kustomization the way `kubectl kustomize` does, for exactly the features that
deploy/k8s uses, so CI can validate the rendered manifests without a kustomize binary.

Supported (anything else in a kustomization is refused, never ignored):
  resources            files, or directories holding a kustomization (rendered recursively)
  configMapGenerator   name + files (`key=path` or `path`), with
  generatorOptions     disableNameSuffixHash: true (the hash suffix is not implemented)
  images               name + newName / newTag / digest, on containers and initContainers
  replicas             name + count
  patches              path (+ optional target: kind/name), strategic merge for maps and
                       for the lists Kubernetes merges by key (containers by name, ...)

Usage: kustomize_render.py DIR  -> the rendered resources as a YAML stream on stdout.
"""

import copy
import os
import sys

import yaml

KNOWN_KEYS = {
    "apiVersion",
    "kind",
    "resources",
    "configMapGenerator",
    "generatorOptions",
    "images",
    "replicas",
    "patches",
}

# Lists that a strategic merge patch merges element by element, by this key (as Kubernetes'
# patchMergeKey for the fields deploy/k8s can patch); other lists are replaced.
MERGE_KEYS = {
    "containers": "name",
    "initContainers": "name",
    "env": "name",
    "volumes": "name",
    "volumeMounts": "mountPath",
    "ports": "containerPort",
    "volumeClaimTemplates": None,  # replaced, as in Kubernetes
}


class RenderError(Exception):
    pass


def load_yaml_docs(path):
    with open(path, encoding="utf-8") as f:
        return [d for d in yaml.safe_load_all(f) if d is not None]


def kustomization_file(directory):
    for name in ("kustomization.yaml", "kustomization.yml", "Kustomization"):
        p = os.path.join(directory, name)
        if os.path.isfile(p):
            return p
    raise RenderError(f"{directory}: no kustomization.yaml")


def generate_configmap(directory, gen, options):
    unknown = set(gen) - {"name", "files"}
    if unknown:
        raise RenderError(f"configMapGenerator {gen.get('name')}: unsupported keys {sorted(unknown)}")
    if not options.get("disableNameSuffixHash"):
        raise RenderError(
            "configMapGenerator without generatorOptions.disableNameSuffixHash: true "
            "(the name hash suffix is not implemented by this renderer)"
        )
    data = {}
    for entry in gen.get("files", []):
        key, _, path = entry.partition("=")
        if not path:
            key, path = os.path.basename(entry), entry
        full = os.path.normpath(os.path.join(directory, path))
        if not full.startswith(os.path.normpath(directory) + os.sep):
            raise RenderError(f"{entry}: files must be inside {directory} (kustomize's load restrictor)")
        with open(full, encoding="utf-8") as f:
            data[key] = f.read()
    return {
        "apiVersion": "v1",
        "kind": "ConfigMap",
        "metadata": {"name": gen["name"]},
        "data": data,
    }


def pod_containers(obj):
    spec = obj.get("spec", {})
    pod = spec.get("template", {}).get("spec", {}) if "template" in spec else spec
    for key in ("initContainers", "containers"):
        for c in pod.get(key, []) or []:
            yield c


def split_image(image):
    if "@" in image:
        name, digest = image.split("@", 1)
        return name, None, digest
    slash = image.rfind("/")
    colon = image.rfind(":")
    if colon > slash:
        return image[:colon], image[colon + 1 :], None
    return image, None, None


def apply_images(objs, images):
    for img in images:
        unknown = set(img) - {"name", "newName", "newTag", "digest"}
        if unknown:
            raise RenderError(f"images entry {img.get('name')}: unsupported keys {sorted(unknown)}")
        for obj in objs:
            for c in pod_containers(obj):
                name, tag, digest = split_image(c.get("image", ""))
                if name != img["name"]:
                    continue
                name = img.get("newName", name)
                if "digest" in img:
                    c["image"] = f"{name}@{img['digest']}"
                    continue
                tag = img.get("newTag", tag)
                if digest is not None and "newTag" not in img:
                    c["image"] = f"{name}@{digest}"
                else:
                    c["image"] = name if tag is None else f"{name}:{tag}"


def strategic_merge(base, patch, field=None):
    if isinstance(base, dict) and isinstance(patch, dict):
        if "$patch" in patch or any(k.startswith("$") for k in patch):
            raise RenderError(f"strategic merge directives ($patch, ...) are not supported ({field})")
        out = dict(base)
        for k, v in patch.items():
            if v is None:
                out.pop(k, None)
            elif k in out:
                out[k] = strategic_merge(out[k], v, k)
            else:
                out[k] = copy.deepcopy(v)
        return out
    if isinstance(base, list) and isinstance(patch, list) and MERGE_KEYS.get(field):
        key = MERGE_KEYS[field]
        out = [copy.deepcopy(x) for x in base]
        for item in patch:
            if not isinstance(item, dict) or key not in item:
                raise RenderError(f"patch list {field}: every element needs its merge key {key!r}")
            for i, existing in enumerate(out):
                if isinstance(existing, dict) and existing.get(key) == item[key]:
                    out[i] = strategic_merge(existing, item, field)
                    break
            else:
                # Kubernetes puts new elements of a merged list first.
                out.insert(0, copy.deepcopy(item))
        return out
    return copy.deepcopy(patch)


def find(objs, kind, name, what):
    hits = [o for o in objs if (kind is None or o.get("kind") == kind) and o.get("metadata", {}).get("name") == name]
    if len(hits) != 1:
        raise RenderError(f"{what}: {len(hits)} resources match kind={kind} name={name}, expected 1")
    return hits[0]


def apply_patches(directory, objs, patches):
    for p in patches:
        unknown = set(p) - {"path", "target"}
        if unknown or "path" not in p:
            raise RenderError(f"patches entry {p}: only `path` (+ `target`) is supported")
        docs = load_yaml_docs(os.path.join(directory, p["path"]))
        for doc in docs:
            target = p.get("target", {})
            unknown = set(target) - {"kind", "name"}
            if unknown:
                raise RenderError(f"patch target {target}: only kind and name are supported")
            kind = target.get("kind", doc.get("kind"))
            name = target.get("name", doc.get("metadata", {}).get("name"))
            obj = find(objs, kind, name, f"patch {p['path']}")
            merged = strategic_merge(obj, {k: v for k, v in doc.items() if k not in ("apiVersion", "kind")})
            obj.clear()
            obj.update(merged)


def apply_replicas(objs, replicas):
    for r in replicas:
        if set(r) != {"name", "count"}:
            raise RenderError(f"replicas entry {r}: needs exactly name and count")
        hits = [
            o
            for o in objs
            if o.get("metadata", {}).get("name") == r["name"]
            and o.get("kind") in ("Deployment", "StatefulSet", "ReplicaSet", "ReplicationController")
        ]
        if not hits:
            raise RenderError(f"replicas: no workload named {r['name']}")
        for o in hits:
            o.setdefault("spec", {})["replicas"] = int(r["count"])


def render(directory):
    kpath = kustomization_file(directory)
    docs = load_yaml_docs(kpath)
    if len(docs) != 1 or not isinstance(docs[0], dict):
        raise RenderError(f"{kpath}: expected one mapping")
    k = docs[0]
    unknown = set(k) - KNOWN_KEYS
    if unknown:
        raise RenderError(f"{kpath}: unsupported kustomization fields {sorted(unknown)}")
    objs = []
    for res in k.get("resources", []):
        path = os.path.normpath(os.path.join(directory, res))
        if os.path.isdir(path):
            objs.extend(render(path))
        elif os.path.isfile(path):
            objs.extend(load_yaml_docs(path))
        else:
            raise RenderError(f"{kpath}: resource {res} does not exist")
    options = k.get("generatorOptions", {})
    unknown = set(options) - {"disableNameSuffixHash"}
    if unknown:
        raise RenderError(f"{kpath}: unsupported generatorOptions {sorted(unknown)}")
    for gen in k.get("configMapGenerator", []):
        objs.append(generate_configmap(directory, gen, options))
    apply_patches(directory, objs, k.get("patches", []))
    apply_images(objs, k.get("images", []))
    apply_replicas(objs, k.get("replicas", []))
    seen = set()
    for o in objs:
        ident = (o.get("apiVersion"), o.get("kind"), o.get("metadata", {}).get("namespace"), o.get("metadata", {}).get("name"))
        if ident in seen:
            raise RenderError(f"{kpath}: resource {ident} is defined twice")
        seen.add(ident)
    return objs


def main(argv):
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[-1], file=sys.stderr)
        return 2
    try:
        objs = render(argv[1])
    except (RenderError, OSError, yaml.YAMLError) as e:
        print(f"kustomize_render: {e}", file=sys.stderr)
        return 1
    yaml.safe_dump_all(objs, sys.stdout, sort_keys=True, default_flow_style=False)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
