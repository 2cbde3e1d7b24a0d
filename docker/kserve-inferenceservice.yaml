# The LSP on KServe, served by Triton from the repository that lsp-export writes:
#   lsp-export --checkpoint best.pt --out lsp.onnx --triton-repo lsp-triton      (lsp-triton/lsp/...)
#   upload lsp-triton/ to the bucket below; kubectl apply -f docker/kserve-inferenceservice.yaml
# FUMET then asks it with: fumet-train ... --lsp v2+http://<ingress host>/lsp
# (the model name is the folder name, --triton-name, default lsp; the client prepares the crops).
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: lsp
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 4
    model:
      modelFormat:
        name: triton
      protocolVersion: v2
      runtime: kserve-tritonserver
      storageUri: s3://models/lsp-triton # the --triton-repo folder (holds lsp/config.pbtxt, lsp/1/model.onnx)
      resources:
        requests:
          cpu: "2"
          memory: 4Gi
        limits:
          cpu: "4"
          memory: 8Gi
          nvidia.com/gpu: "1" # drop with --triton-instances cpu for a CPU-only deployment
