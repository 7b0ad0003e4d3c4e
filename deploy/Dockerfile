# An image with the neuraloc binary, for the mapping jobs and `neuraloc serve`.
# Build from the repository root:  docker build -f deploy/Dockerfile -t neuraloc .
# Model weights are not in the image: mount them and set NEURALOC_MODELS.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p neuraloc-cli

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates jq \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/neuraloc /usr/local/bin/neuraloc
ENV NEURALOC_MODELS=/models
ENTRYPOINT ["neuraloc"]
