# Merges the shards of deploy/k8s/eval-shards.yaml into <run>/merged once that job has completed.
apiVersion: batch/v1
kind: Job
metadata:
  name: h2r-eval-merge
spec:
  backoffLimit: 1
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: h2r:latest
          env:
            - { name: SUITE, value: basic }
            - { name: POLICY, value: scripted }
            - { name: SEED, value: "0" }
          command: ["/bin/sh", "-c"]
          args:
            - >-
              run="/results/$SUITE-$POLICY-seed$SEED";
              exec h2r merge "$run"/shard-* --out "$run/merged"
          volumeMounts:
            - { name: results, mountPath: /results }
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: h2r-results
