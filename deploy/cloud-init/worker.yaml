#cloud-config
# A polab worker on a fresh cloud VM (Debian or Ubuntu): installs Docker, and runs the worker
# image under systemd, restarted on failure and stopped gracefully (the job is checkpointed and
# handed back, and any machine resumes it from the server's artifact store) when the VM shuts
# down or is preempted. Once the queue has stayed empty for POLAB_IDLE_SECONDS the worker exits
# and the VM powers off, so that an idle fleet costs nothing (a spot or preemptible VM that is
# "stopped" is not billed for its cores). Set the values in /etc/polab/worker.env below before
# use (or template them in from your provisioning tool).
package_update: true
packages:
  - docker.io

write_files:
  - path: /etc/polab/worker.env
    permissions: "0600"
    content: |
      POLAB_SERVER=https://polab.example.org
      POLAB_TOKEN=polab_...
      POLAB_IMAGE=ghcr.io/polab/polab-worker:latest
      POLAB_IDLE_SECONDS=600
  - path: /etc/systemd/system/polab-worker.service
    permissions: "0644"
    content: |
      [Unit]
      Description=polab worker
      After=docker.service network-online.target
      Wants=network-online.target
      Requires=docker.service
      SuccessAction=poweroff

      [Service]
      EnvironmentFile=/etc/polab/worker.env
      ExecStartPre=-/usr/bin/docker rm -f polab-worker
      ExecStartPre=/usr/bin/docker pull ${POLAB_IMAGE}
      ExecStart=/usr/bin/docker run --rm --name polab-worker \
          --env-file /etc/polab/worker.env \
          --volume polab-work:/var/lib/polab/work \
          ${POLAB_IMAGE} --concurrency 1 --exit-when-idle ${POLAB_IDLE_SECONDS}
      ExecStop=/usr/bin/docker stop --time 240 polab-worker
      TimeoutStopSec=300
      # A failure restarts the worker; its exit when idle (status 0) powers the VM off.
      Restart=on-failure
      RestartSec=10

      [Install]
      WantedBy=multi-user.target

runcmd:
  - [systemctl, daemon-reload]
  - [systemctl, enable, --now, polab-worker.service]
