# The DVAC-rs image: the three binaries (learner, actor, the offline tools that `cluster` runs on
# its final checkpoint) and MuJoCo's shared library, in the layout their rpath
# expects (target/release/<bin> finds ../../.mujoco/lib). Build from the repository root:
#   docker build -f deploy/Dockerfile -t dvac-rs:latest .
FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3-pip && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN make build

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/dvac dvac && mkdir -p /var/lib/dvac && chown dvac /var/lib/dvac
COPY --from=build /src/.mujoco/lib /opt/dvac/.mujoco/lib
COPY --from=build /src/target/release/dvac-learner /src/target/release/dvac-actor /src/target/release/dvac-eval \
    /opt/dvac/target/release/
COPY --from=build /src/deploy/configs /opt/dvac/configs
ENV PATH=/opt/dvac/target/release:$PATH
USER dvac
WORKDIR /var/lib/dvac
# gRPC, metrics
EXPOSE 50051 9100
ENTRYPOINT ["dvac-learner"]
