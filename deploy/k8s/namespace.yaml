# Everything of policy-advice lives in one namespace.
apiVersion: v1
kind: Namespace
metadata:
  name: advice
  labels:
    app.kubernetes.io/part-of: policy-advice
    # The pods run as non-root with no capabilities: enforce the restricted profile.
    pod-security.kubernetes.io/enforce: restricted
