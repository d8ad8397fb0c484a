# An h2r evaluation as a Kubernetes Indexed Job: one pod per shard, results on a shared volume.
# kubectl apply -f deploy/k8s/eval-shards.yaml
# kubectl wait --for=condition=complete --timeout=24h job/h2r-eval-shards
# kubectl apply -f deploy/k8s/merge.yaml        (or run deploy/k8s/run.sh, which does all three)
# Change SHARDS together with completions/parallelism. A pod that is restarted resumes its shard.
apiVersion: batch/v1
kind: Job
metadata:
  name: h2r-eval-shards
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: h2r
          image: h2r:latest            # an image with the h2r binary, assets/ and Mesa (lavapipe)
          resources:
            requests: { cpu: "2", memory: 8Gi }
          env:
            - { name: SHARDS, value: "8" }
            - { name: SUITE, value: basic }
            - { name: POLICY, value: scripted }
            - { name: SEED, value: "0" }
          command: ["/bin/sh", "-c"]
          args:
            - >-
              i=$((JOB_COMPLETION_INDEX + 1));
              exec h2r eval --suite "$SUITE" --policy "$POLICY" --seed "$SEED" --workers 2
              --shard "$i/$SHARDS" --resume --out "/results/$SUITE-$POLICY-seed$SEED/shard-$i"
          volumeMounts:
            - { name: results, mountPath: /results }
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: h2r-results      # ReadWriteMany, shared with the merge job
