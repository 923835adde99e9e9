# Rollout workers: any number of replicas, scaled up and down at will (the run's outcome
# does not depend on how many there are); each runs one rollout process per CPU it requests.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: poet-worker
  labels:
    app.kubernetes.io/name: poet
    app.kubernetes.io/component: worker
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: poet
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: poet
        app.kubernetes.io/component: worker
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      terminationGracePeriodSeconds: 10
      containers:
        - name: worker
          image: poet-zenoh:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["worker"]
          env:
            - name: POET_CONNECT
              value: tls/poet-coordinator:7447
            - name: POET_TLS_DIR
              value: /etc/poet/tls
            - name: POET_SECRET_FILE
              value: /etc/poet/secret/secret
            # One process per requested CPU (the container sees every core of its node).
            - name: POET_PROCESSES
              valueFrom:
                resourceFieldRef:
                  containerName: worker
                  resource: requests.cpu
                  divisor: "1"
          resources:
            requests:
              cpu: "4"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: cache
              mountPath: /var/cache/poet
            - name: tmp
              mountPath: /tmp
            - name: secret
              mountPath: /etc/poet/secret
              readOnly: true
            - name: tls
              mountPath: /etc/poet/tls
              readOnly: true
      volumes:
        - name: cache
          emptyDir:
            sizeLimit: 1Gi
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 16Mi
        - name: secret
          secret:
            secretName: poet-run
            defaultMode: 0400
        - name: tls
          secret:
            secretName: poet-tls-worker
            defaultMode: 0400
