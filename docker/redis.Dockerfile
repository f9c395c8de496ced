# Redis from Debian's packages on the project's base image, for machines with no container
# registry (compose: INTERDIFF_REDIS_IMAGE=interdiff-redis:bookworm); elsewhere compose uses
# the official redis image.
ARG BASE=interdiff-base:bookworm
FROM ${BASE}
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends redis-server \
    && rm -rf /var/lib/apt/lists/* && mkdir -p /data
WORKDIR /data
CMD ["redis-server"]
