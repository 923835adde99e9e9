# The run's coordinator: one replica, its database on a PersistentVolumeClaim, reached by the
# workers through the Service poet-coordinator on the Zenoh port over mutual TLS.
apiVersion: v1
kind: Service
metadata:
  name: poet-coordinator
  labels:
    app.kubernetes.io/name: poet
    app.kubernetes.io/component: coordinator
spec:
  selector:
    app.kubernetes.io/name: poet
    app.kubernetes.io/component: coordinator
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: poet-coordinator
  labels:
    app.kubernetes.io/name: poet
    app.kubernetes.io/component: coordinator
spec:
  # One writer per database: never more than one replica.
  replicas: 1
  serviceName: poet-coordinator
  selector:
    matchLabels:
      app.kubernetes.io/name: poet
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: poet
        app.kubernetes.io/component: coordinator
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # SIGTERM ends the run at once, keeping its last committed iteration.
      terminationGracePeriodSeconds: 30
      containers:
        - name: coordinator
          image: poet-zenoh:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["coordinator", "--preset", "paper"]
          env:
            - name: POET_LISTEN
              value: tls/0.0.0.0:7447
            - name: POET_TLS_DIR
              value: /etc/poet/tls
            - name: POET_SECRET_FILE
              value: /etc/poet/secret/secret
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: run
              mountPath: /var/lib/poet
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
          emptyDir: {}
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
            secretName: poet-tls-coordinator
            defaultMode: 0400
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
