# One image for both rig processes (plant and ECU); docker-compose.yml starts two services from it.
FROM python:3.11-slim-bookworm
RUN apt-get update \
 && apt-get install -y --no-install-recommends can-utils iproute2 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/btms-hil
COPY pyproject.toml README.md ./
COPY plant_sim ./plant_sim
COPY ecu_ctrl ./ecu_ctrl
COPY dbc ./dbc
COPY btms_hil ./btms_hil
COPY btms_schema ./btms_schema
RUN pip install --no-cache-dir .
# Runs are written here (mounted as a volume by docker-compose.yml).
VOLUME ["/runs"]
ENTRYPOINT ["btms"]
