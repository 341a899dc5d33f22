# A DVAC-rs training cluster on Kubernetes: one learner (checkpoints on a volume) and a
# StatefulSet of actors over gRPC. Create the token first, then apply:
#   kubectl -n dvac create secret generic dvac-auth --from-literal=token="$(openssl rand -hex 32)"
#   kubectl apply -k deploy/k8s
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dvac
resources:
  - namespace.yaml
  - learner.yaml
  - actors.yaml
configMapGenerator:
  - name: dvac-config
    files:
      - learner.toml
