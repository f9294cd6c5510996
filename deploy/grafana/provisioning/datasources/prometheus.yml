# The swarm's Prometheus (compose.yaml service `prometheus`). The dashboard refers to it by uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: dmpc-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s   # = scrape_interval in deploy/prometheus/prometheus.yml
      httpMethod: POST
