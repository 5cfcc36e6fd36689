#!/usr/bin/env bash
# Install the edge daemon as a systemd service on the boat computer (run as root).
#   systemd/install.sh [CONFIG.yaml]
set -euo pipefail
src="$(cd "$(dirname "$0")/.." && pwd)"
config="${1:-$src/systemd/config.example.yaml}"

id edge >/dev/null 2>&1 || adduser --system --group --home /var/lib/edge --no-create-home edge
usermod -aG dialout,video edge 2>/dev/null || true
install -d -m 0755 /opt/edge
python3 -m venv /opt/edge/venv
/opt/edge/venv/bin/pip install --upgrade pip
/opt/edge/venv/bin/pip install "$src"
install -m 0644 "$src/README.md" /opt/edge/README.md
install -d -m 0750 -o root -g edge /etc/edge
[ -f /etc/edge/config.yaml ] || install -m 0640 -o root -g edge "$config" /etc/edge/config.yaml
/opt/edge/venv/bin/edge check-config /etc/edge/config.yaml
install -m 0644 "$src/systemd/edge.service" /etc/systemd/system/edge.service
systemctl daemon-reload
echo "installed; start with: systemctl enable --now edge.service"
